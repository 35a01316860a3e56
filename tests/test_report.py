"""``spiralwatch report``: a self-contained HTML report, rendered in headless Chromium.

The reports of the shipped recordings are built once per module, in parallel
subprocesses through the real command line (``--json``). The HTML must not reference any
external resource (every ``<img>`` a ``data:`` URI) and must carry every section; headless
Chromium (Debian's ``chromium`` package, installed by the CI setup; the rendering tests
skip without it) must render a non-blank page in which every figure decoded
(``data-figures-loaded`` written by the page's own script, read back with ``--dump-dom``).
"""

from __future__ import annotations

import base64
import json
import os
import re
import subprocess
import sys
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest

import model
from monitor import cli
from monitor.apps.report import report

ROOT = Path(__file__).resolve().parents[1]
RECORDINGS = ROOT / "recordings"
CASES = {
    "displacement": ("displacement_backward.mcap", "compressor_seal"),
    "paper": ("paper_test_3600rpm.mcap", "tg450"),
    "survey": ("speed_survey.mcap", "tg450"),  # speed changes: Bode plots
}
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
STIFFER = """name = "stiffer DE bearing"
[[bearing]]
name = "Bearing 0"
kxx_factor = 2.0
kyy_factor = 2.0
"""
HALF_HEAT = """name = "low-friction seal"
[heat]
ratio_factor = 0.5
"""


def _missing(case) -> str | None:
    rec, machine = CASES[case]
    if not (RECORDINGS / rec).exists():
        return f"recordings/{rec} is not in the working tree"
    if machine not in model.available_machines():
        return f"machine {machine!r} is not shipped"
    return None


def _cli_args(case, out: Path, mods=()):
    rec, machine = CASES[case]
    args = ["report", str(RECORDINGS / rec), "--machine", machine, "-o", str(out), "--json",
            "--campbell-points", "24"]
    for m in mods:
        args += ["--whatif", str(m)]
    return args


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """{case: (json document, html path)} for every case whose recording and machine exist."""
    d = tmp_path_factory.mktemp("report")
    (d / "stiffer.toml").write_text(STIFFER)
    (d / "half.toml").write_text(HALF_HEAT)
    procs = {}
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MPLBACKEND="Agg")
    for case in CASES:
        if _missing(case):
            continue
        mods = (d / "stiffer.toml", d / "half.toml") if case == "displacement" else ()
        argv = _cli_args(case, d / f"{case}.html", mods)
        code = ("import sys, monitor.cli.report; from monitor import cli; "
                f"sys.exit(cli.main({argv!r}))")
        procs[case] = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                                       stderr=subprocess.PIPE, text=True)
    out = {}
    for case, p in procs.items():
        so, se = p.communicate(timeout=900)  # a shared 2-core machine: minutes per report under load
        assert p.returncode == 0, f"{case}: exit {p.returncode}\n{se[-3000:]}"
        assert so.count("\n") == 1, "exactly one JSON line on stdout"
        out[case] = (json.loads(so), d / f"{case}.html")
    return out


def _get(built, case):
    why = _missing(case)
    if why:
        pytest.skip(why)
    return built[case]


class _Refs(HTMLParser):
    def __init__(self):
        super().__init__()
        self.refs, self.imgs, self.scripts, self.links, self.sections = [], [], [], [], []

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        for k in ("src", "href", "srcset", "poster", "data"):
            if k in a and a[k] is not None:
                self.refs.append((tag, k, a[k]))
        if tag == "img":
            self.imgs.append(a.get("src", ""))
        if tag == "script":
            self.scripts.append(a)
        if tag == "link":
            self.links.append(a)
        if tag == "section":
            self.sections.append(a.get("id"))


# --------------------------------------------------------------------------- HTML content


@pytest.mark.parametrize("case", list(CASES))
def test_report_json_and_sections(built, case):
    doc, path = _get(built, case)
    assert doc["schema"] == "spiralwatch.report/1"
    assert Path(doc["html"]) == path and path.exists()
    assert doc["bytes"] == path.stat().st_size
    assert doc["sections"] == [s for s, _ in report.SECTIONS]
    assert doc["figures"] >= 6  # polar, trends, timeline, stability, Campbell, what-if
    assert doc["findings"] and doc["status"] in ("alert", "warning", "ok")
    text = path.read_text(encoding="utf-8")
    p = _Refs()
    p.feed(text)
    assert p.sections == [s for s, _ in report.SECTIONS]
    for title in (t for _, t in report.SECTIONS):
        assert title in text
    assert len(p.imgs) == doc["figures"]
    assert "Bently orientation: 0° lag at each probe" in text  # the default polar convention, stated
    crit = text[text.index('id="campbell"'):text.index('id="whatif"')]
    assert all(h in crit for h in ("whirl", "h/v", "forward share"))
    assert "speed-dependent bearing/seal tables" not in text


@pytest.mark.parametrize("case", list(CASES))
def test_report_is_self_contained(built, case):
    _, path = _get(built, case)
    text = path.read_text(encoding="utf-8")
    p = _Refs()
    p.feed(text)
    for tag, key, val in p.refs:
        assert not re.match(r"\s*(https?:)?//", val), f"<{tag} {key}={val[:60]!r}> is an external resource"
        if tag != "a":
            assert val.startswith("data:"), f"<{tag} {key}> is not a data: URI: {val[:60]!r}"
    for src in p.imgs:
        assert src.startswith("data:image/png;base64,")
        assert base64.b64decode(src.split(",", 1)[1])[:8] == PNG_MAGIC
    assert not p.links, "no <link> (stylesheets, fonts, icons) allowed"
    assert all("src" not in s for s in p.scripts), "inline scripts only"
    assert not re.search(r"url\(\s*['\"]?(https?:)?//", text), "no external url() in CSS"
    assert "@import" not in text


def test_bode_plots_only_with_speed_changes(built):
    # one Bode plot per probe when the speed changes (the speed survey), none at constant speed
    doc, path = _get(built, "survey")
    text = path.read_text()
    n_probes = len({s for s in re.findall(r'alt="Bode plot ([^"]+)"', text)})
    assert n_probes >= 2 and text.count('alt="Bode plot ') == n_probes
    assert "critical speeds dashed" in text  # the model's 1x critical speeds are marked
    _, paper = _get(built, "paper")
    assert 'alt="Bode plot ' not in paper.read_text()


def test_displacement_findings_and_whatifs(built):
    doc, path = _get(built, "displacement")
    assert doc["identifiable"] and doc["answer"]["family"] == "DRUM"
    assert doc["answer"]["mechanism"] == "displacement" and doc["answer"]["direction"] == "backward"
    first = doc["findings"][0]
    assert "DRUM" in first and "displacement" in first
    assert any("Backward spiral at 7000 rpm" in f for f in doc["findings"])
    assert any("Threshold exceeded at 7000 rpm" in f for f in doc["findings"])
    names = [w["name"] for w in doc["whatifs"]]
    assert names == ["stiffer DE bearing", "low-friction seal"]  # given files replace the default study
    half = doc["whatifs"][1]
    assert half["after"]["h_rated"] == pytest.approx(0.5 * half["before"]["h_rated"])
    assert half["after"]["stable_at_rated"]
    text = path.read_text(encoding="utf-8")
    assert "stiffer DE bearing" in text and "bearing Bearing 0" in text


def test_paper_findings(built):
    doc, _ = _get(built, "paper")
    first = doc["findings"][0]
    assert doc["identifiable"], first
    assert doc["answer"]["mechanism"] == "velocity" and doc["answer"]["direction"] == "forward"
    assert "slip rings" in first.lower()
    assert any("Forward spiral at 3600 rpm" in f for f in doc["findings"])
    assert any("straight line" in f for f in doc["findings"])  # brushes out: the return measures q


# --------------------------------------------------------------------------- headless Chromium


def _chromium():
    exe = report.find_chromium()
    if exe is None:
        pytest.skip("headless Chromium not installed (CI installs Debian's `chromium` package: "
                    "apt-get install -y chromium)")
    return exe


@pytest.mark.parametrize("case", list(CASES))
def test_report_renders_in_chromium(built, case, tmp_path):
    from PIL import Image

    _, path = _get(built, case)
    exe = _chromium()
    shot = tmp_path / f"{case}.png"
    r = report.chromium_run(path, f"--screenshot={shot}", "--hide-scrollbars", chromium=exe, window="1280,4000")
    assert shot.exists(), f"no screenshot (exit {r.returncode}): {r.stderr[-1500:]}"
    img = np.asarray(Image.open(shot).convert("RGB"), float)
    assert img.shape[:2] == (4000, 1280)
    grey = img.mean(axis=2)
    assert grey.std() > 20.0, "the page looks blank (no contrast)"
    non_white = float((grey < 235).mean())
    assert non_white > 0.04, f"only {100 * non_white:.1f} % non-white pixels"
    # colour from the figures (header bar excluded): viridis scatter, coloured lines, badges
    sat = img[200:].max(axis=2) - img[200:].min(axis=2)
    assert float((sat > 40).mean()) > 0.003, "no coloured pixels below the header: figures missing?"
    # every <img> decoded: the page's own script counts them after the load event
    dom = report.chromium_run(path, "--dump-dom", chromium=exe, window="1280,4000").stdout
    m_loaded = re.search(r'data-figures-loaded="(\d+)"', dom)
    m_total = re.search(r'data-figures-total="(\d+)"', dom)
    assert m_loaded and m_total, "the page's load script did not run"
    assert int(m_total.group(1)) >= 6
    assert m_loaded.group(1) == m_total.group(1), f"{m_loaded.group(1)} of {m_total.group(1)} figures decoded"


def test_report_prints_to_pdf(built, tmp_path):
    _, path = _get(built, "displacement")
    exe = _chromium()
    pdf = report.print_pdf(path, tmp_path / "r.pdf", chromium=exe)
    data = pdf.read_bytes()
    assert data[:5] == b"%PDF-" and len(data) > 50_000
    assert len(re.findall(rb"/Type\s*/Page[^s]", data)) >= 3


# --------------------------------------------------------------------------- command-line errors (fast)


def run(capsys, *argv):
    import monitor.cli.report  # noqa: F401  (registers the command)

    code = cli.main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_report_cli_errors(capsys, tmp_path, monkeypatch):
    rec = str(RECORDINGS / CASES["displacement"][0])
    code, _, err = run(capsys, "report", str(tmp_path / "nope.mcap"), "-o", str(tmp_path / "r.html"))
    assert code == 2 and "does not exist" in err
    if not Path(rec).exists():
        return
    code, _, err = run(capsys, "report", rec, "-o", str(tmp_path / "r.pdf"))
    assert code == 2 and "must end in .html" in err
    code, _, err = run(capsys, "report", rec, "-o", str(tmp_path / "no" / "r.html"))
    assert code == 2 and "does not exist" in err
    code, _, err = run(capsys, "report", rec, "-o", str(tmp_path / "r.html"), "--whatif", str(tmp_path / "m.toml"))
    assert code == 2 and "m.toml" in err
    (tmp_path / "bad.toml").write_text("[heat]\nratio = 2\n")
    code, _, err = run(capsys, "report", rec, "-o", str(tmp_path / "r.html"), "--whatif", str(tmp_path / "bad.toml"))
    assert code == 2 and "unknown key" in err
    monkeypatch.setattr(report, "find_chromium", lambda: None)
    code, _, err = run(capsys, "report", rec, "-o", str(tmp_path / "r.html"), "--pdf")
    assert code == 2 and "Chromium" in err and "apt-get install chromium" in err
    assert not (tmp_path / "r.html").exists()
