"""Building blocks of the report page: constants, the Report value, HTML formatting
helpers (escaping, numbers with intervals, tables, embedded images) and the inline CSS and
script. Pure string work, no figures and no computation."""

from __future__ import annotations

import base64
import html
import math
import time
from dataclasses import dataclass, field

import numpy as np

from spiralwatch_errors import SpiralwatchError

SCHEMA = "spiralwatch.report/1"
RPM = math.pi / 30.0
SECTIONS = (
    ("findings", "Findings"),
    ("data", "Machine and data"),
    ("vibration", "Polar plots and trends"),
    ("estimates", "Spiral estimates"),
    ("detection", "Detection timeline and alarms"),
    ("diagnosis", "Diagnosis"),
    ("stability", "Stability chart"),
    ("campbell", "Campbell diagram"),
    ("whatif", "Modification what-ifs"),
    ("method", "Method and conventions"),
)
MECH_INPUT = {"displacement": "shaft displacement", "velocity": "shaft velocity", "acceleration": "shaft acceleration"}
MECH_RATIO = {"displacement": "pΩ/q", "velocity": "pΩ²/q", "acceleration": "pΩ³/q"}


class ReportError(SpiralwatchError, ValueError):
    """The report cannot be built or printed (bad output path, no Chromium for --pdf)."""


@dataclass
class Report:
    """A built report: the HTML text and what went into it."""

    html: str
    recording: str
    machine: str | None
    sections: list
    figures: int
    findings: list
    status: str                     # "alert", "warning" or "ok"
    identifiable: bool
    answer: dict | None
    whatifs: list = field(default_factory=list)
    warnings: list = field(default_factory=list)
    seconds: float = 0.0

    def to_dict(self) -> dict:
        return {"recording": self.recording, "machine": self.machine, "sections": list(self.sections),
                "figures": self.figures, "findings": list(self.findings), "status": self.status,
                "identifiable": self.identifiable, "answer": self.answer, "whatifs": list(self.whatifs),
                "warnings": list(self.warnings), "seconds": self.seconds}


class Raw(str):
    """Text that is already HTML (not escaped again)."""


def _e(x) -> str:
    return x if isinstance(x, Raw) else html.escape(str(x), quote=True)


def _fin(x) -> bool:
    return x is not None and isinstance(x, (int, float, np.floating, np.integer)) and math.isfinite(float(x))


def _g(x, digits=3, none="–") -> str:
    if not _fin(x):
        return none
    x = float(x)
    if x != 0 and (abs(x) < 1e-3 or abs(x) >= 1e5):
        m, ex = f"{x:.{max(digits - 1, 0)}e}".split("e")
        return Raw(f"{m}×10<sup>{int(ex)}</sup>")
    return f"{x:.{digits}g}"


def _f(x, spec=".0f", none="–") -> str:
    return format(float(x), spec) if _fin(x) else none


def _utc(t, seconds=False) -> str:
    return time.strftime("%Y-%m-%d %H:%M" + (":%S" if seconds else "") + " UTC", time.gmtime(t))


def _clock(t) -> str:
    return time.strftime("%H:%M", time.gmtime(t))


def _since(t, t_ref) -> str:
    d = t - t_ref
    h, r = divmod(abs(d), 3600.0)
    return f"{'-' if d < 0 else ''}{int(h)}:{int(r // 60):02d}"


def _dur(s) -> str:
    if not _fin(s):
        return "–"
    if s < 3600:
        return f"{s / 60:.0f} min"
    return f"{s / 3600:.1f} h"


def _table(headers, rows, cls="", num=None) -> str:
    """HTML table; ``num``: indices of right-aligned (numeric) columns (default all but 0)."""
    num = set(range(1, len(headers))) if num is None else set(num)
    out = [f'<table class="{cls}"><thead><tr>']
    out += [f'<th class="{"n" if i in num else ""}">{_e(h)}</th>' for i, h in enumerate(headers)]
    out.append("</tr></thead><tbody>")
    for r in rows:
        out.append("<tr>" + "".join(f'<td class="{"n" if i in num else ""}">{_e(c)}</td>' for i, c in enumerate(r))
                   + "</tr>")
    out.append("</tbody></table>")
    return "".join(out)


def _badge(passed) -> Raw:
    if passed is True:
        return Raw('<span class="badge pass">pass</span>')
    if passed is False:
        return Raw('<span class="badge fail">fail</span>')
    return Raw('<span class="badge void">void</span>')


def _period_min(omega) -> float | None:
    return 2 * math.pi / abs(omega) / 60.0 if omega else None


def _period_interval_min(omega, std):
    lo_w, hi_w = abs(omega) - 1.96 * std, abs(omega) + 1.96 * std
    lo = 2 * math.pi / hi_w / 60 if hi_w > 0 else math.inf
    hi = 2 * math.pi / lo_w / 60 if lo_w > 0 else math.inf
    return lo, hi


def _interval_digits(lo, hi, x):
    """Decimals so that a 95 % interval lo-hi around x does not collapse to one number."""
    w = abs(hi - lo) if _fin(lo) and _fin(hi) else abs(x)
    return 0 if w >= 4 else 1 if w >= 0.4 else 2


def _period_text(o, html_=False):
    """'75.1 min (95 %: 74.9-75.3 min)' for an observation."""
    per = _period_min(o.omega_rad_s)
    lo, hi = _period_interval_min(o.omega_rad_s, o.omega_std)
    dg = _interval_digits(lo, hi, per)
    hi_s = f"{hi:.{dg}f}" if _fin(hi) else "∞"
    return f"{per:.{dg}f} min (95 %: {lo:.{dg}f}–{hi_s} min)"


def _pm(x, s, digits=3) -> Raw:
    """x ± 1.96 s (95 %) with a shared exponent."""
    if not _fin(x):
        return Raw("–")
    s = 1.96 * s if _fin(s) else None
    if x != 0 and (abs(x) < 1e-2 or abs(x) >= 1e4):
        ex = int(math.floor(math.log10(abs(x))))
        m = x / 10**ex
        ms = "" if s is None else f" ± {s / 10**ex:.{digits - 1}f}"
        return Raw(f"({m:.{digits - 1}f}{ms})×10<sup>{ex}</sup>")
    return Raw(f"{x:.{digits}g}" + ("" if s is None else f" ± {s:.2g}"))


def _img(data, alt: str, caption: str, counter: list, max_width=None) -> str:
    """A numbered figure: ``data`` is PNG bytes or a matplotlib Figure (rendered and closed)."""
    if not isinstance(data, bytes):
        from monitor.apps.report.figures import png

        data = png(data)
    counter.append(alt)
    b64 = base64.b64encode(data).decode("ascii")
    style = f' style="max-width:{max_width}px"' if max_width else ""
    return (f'<figure><img alt="{_e(alt)}"{style} src="data:image/png;base64,{b64}">'
            f"<figcaption>Figure {len(counter)}. {_e(caption)}</figcaption></figure>")


def _strip_tags(x) -> str:
    import re

    return re.sub(r"<[^>]+>", "", x if isinstance(x, Raw) else html.escape(str(x)))


def _version() -> str:
    try:
        from importlib.metadata import version

        return version("spiralwatch")
    except Exception:  # noqa: BLE001 - not installed: the source tree
        return "(source tree)"


CSS = """
:root{--ink:#1b2330;--muted:#6b7480;--line:#d9dee5;--bg:#f6f8fa;--red:#c62828;--amber:#e69500;--green:#2e7d32;
--blue:#1f3b73}
*{box-sizing:border-box}
body{margin:0;background:#fff;color:var(--ink);font:14px/1.5 "Helvetica Neue",Helvetica,Arial,"Liberation Sans",
"DejaVu Sans",sans-serif;-webkit-print-color-adjust:exact;print-color-adjust:exact}
main{max-width:1160px;margin:0 auto;padding:0 32px 48px}
header.top{background:var(--blue);color:#fff;padding:22px 0 18px}
header.top .inner{max-width:1160px;margin:0 auto;padding:0 32px}
header.top h1{margin:0;font-size:24px;font-weight:600;letter-spacing:.2px}
header.top .sub{margin-top:4px;color:#cfd8e6;font-size:13px}
h2{font-size:19px;margin:36px 0 10px;padding-bottom:6px;border-bottom:2px solid var(--line);color:var(--blue)}
h2 .num{color:var(--muted);font-weight:400;margin-right:8px}
h3{font-size:15px;margin:22px 0 8px}
p.lead{color:#37404c}
.muted{color:var(--muted)}
code{font:12.5px "DejaVu Sans Mono",Menlo,Consolas,monospace;background:var(--bg);padding:1px 4px;border-radius:3px}
.tiles{display:grid;grid-template-columns:repeat(5,1fr);gap:12px;margin:22px 0 14px}
.tile{border:1px solid var(--line);border-radius:8px;padding:10px 12px;background:var(--bg)}
.tile .k{font-size:11px;text-transform:uppercase;letter-spacing:.6px;color:var(--muted)}
.tile .v{font-size:18px;font-weight:600;margin-top:2px}
.tile .s{font-size:12px;color:var(--muted)}
.findings{border:1px solid var(--line);border-left:6px solid var(--amber);border-radius:8px;padding:14px 20px;
background:#fffaf0;margin:6px 0 10px}
.findings.alert{border-left-color:var(--red);background:#fff5f5}
.findings.ok{border-left-color:var(--green);background:#f3faf4}
.findings .label{font-size:11px;text-transform:uppercase;letter-spacing:.8px;color:var(--muted);font-weight:600}
.findings h2{border:0;margin:0 0 6px;padding:0;font-size:18px;color:var(--ink)}
.findings ul{margin:6px 0 2px;padding-left:20px}
.findings li{margin:4px 0}
.findings .note{color:var(--muted)}
.warnings{color:var(--red);font-size:13px}
nav.toc{font-size:13px;color:var(--muted);margin:10px 0 0;display:flex;flex-wrap:wrap;gap:4px 16px}
nav.toc a{color:var(--blue);text-decoration:none;white-space:nowrap}
table.alarms td:first-child{white-space:nowrap}table.alarms td:nth-child(3){white-space:nowrap}
table{border-collapse:collapse;width:100%;margin:8px 0 14px;font-size:13px}
th,td{padding:5px 9px;border-bottom:1px solid var(--line);vertical-align:top;text-align:left}
th{background:var(--bg);font-weight:600;font-size:12px;color:#37404c;border-bottom:2px solid var(--line)}
td.n,th.n{text-align:right;font-variant-numeric:tabular-nums;white-space:nowrap}
tbody tr:nth-child(even) td{background:#fbfcfd}
table.kv td:first-child{width:150px;color:var(--muted);white-space:nowrap}
table.kv thead{display:none}
table.evidence td:nth-child(4){color:#37404c}
.cols{display:grid;grid-template-columns:1fr 1fr;gap:24px}
figure{margin:14px 0 20px;page-break-inside:avoid;break-inside:avoid}
figure img{display:block;max-width:100%;height:auto;margin:0 auto;border:1px solid var(--line);border-radius:4px}
figcaption{font-size:12.5px;color:var(--muted);margin-top:6px}
.badge{display:inline-block;padding:0 7px;border-radius:9px;font-size:11px;font-weight:600;color:#fff}
.badge.pass{background:var(--green)}.badge.fail{background:var(--red)}.badge.void{background:#9e9e9e}
.hl-red{color:var(--red);font-weight:600}.hl-amber{color:var(--amber);font-weight:600}
.hl-green{color:var(--green);font-weight:600}
.verdict{padding:8px 12px;border-radius:6px;background:var(--bg)}
.verdict.ok{border-left:4px solid var(--green)}.verdict.warn{border-left:4px solid var(--amber)}
.bar{display:inline-block;width:60px;height:8px;background:#e3e7ec;border-radius:4px;vertical-align:middle;
position:relative;overflow:hidden}
.bar::after{content:"";position:absolute;left:0;top:0;bottom:0;width:var(--w);background:var(--blue)}
ul.method li{margin:4px 0}
footer{color:var(--muted);font-size:12px;border-top:1px solid var(--line);margin-top:36px;padding-top:10px}
@media (max-width:900px){.cols{grid-template-columns:1fr}.tiles{grid-template-columns:repeat(3,1fr)}}
@page{size:A4;margin:12mm 10mm}
@media print{body{font-size:12px}header.top{padding:12px 0}header.top .inner,main{padding:0 4px}
nav.toc{display:none}h2{break-after:avoid;margin-top:24px}.cols{grid-template-columns:1fr}
.tiles{grid-template-columns:repeat(5,1fr);gap:6px}.tile .v{font-size:15px}table{font-size:11px}
th,td{padding:3px 6px}tr{break-inside:avoid}.findings{break-inside:avoid}}
"""
SCRIPT = """
window.addEventListener('load', function () {
  var imgs = document.images, ok = 0;
  for (var i = 0; i < imgs.length; i++) { if (imgs[i].complete && imgs[i].naturalWidth > 0) ok++; }
  document.body.setAttribute('data-figures-loaded', String(ok));
  document.body.setAttribute('data-figures-total', String(imgs.length));
});
"""
