"""Plotting API: figure functions take ax=/fig= and return the Figure; Campbell plot
colours and labels; to_frame() of the model results."""

import matplotlib

matplotlib.use("Agg", force=True)

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

import model  # noqa: E402
from model.plots import mode_colours, plot_campbell, plot_stability_chart, save_figure  # noqa: E402

RPM = np.pi / 30


@pytest.fixture(scope="module")
def demo():
    return model.load_machine("demo_sr")


@pytest.fixture(scope="module")
def cb(demo):
    return model.campbell_diagram(demo, np.linspace(0.0, 4000.0, 9) * RPM, n_modes=12)


@pytest.fixture(scope="module")
def chart(demo):
    return model.stability_chart(demo, np.linspace(1000.0, 4000.0, 7) * RPM)


def test_campbell_returns_figure_draws_into_fig_and_saves(cb, tmp_path):
    fig = plt.figure()
    out = plot_campbell(cb, rated_rpm=3000.0, fig=fig)
    assert out is fig and len(fig.axes) == 2
    p = save_figure(out, tmp_path / "c.png")
    assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="pass fig="):
        plot_campbell(cb, ax=plt.figure().subplots())


def test_campbell_colours_distinct_frequency_range_and_no_one_point_labels(cb):
    assert len({matplotlib.colors.to_hex(c) for c in mode_colours(25)}) == 25
    fig = plot_campbell(cb, rated_rpm=3000.0)
    ax1 = fig.axes[0]
    assert ax1.get_ylim()[1] == pytest.approx(1.5 * 4000.0)  # default: 1.5 x the top speed
    assert cb.wd_rad_s.shape[1] > 10  # more modes than tab10 has colours
    hexes = {matplotlib.colors.to_hex(line.get_color()) for line in ax1.get_lines()}
    colours = {h for h in hexes if not h[1:3] == h[3:5] == h[5:7]}  # greys: the 1x line, markers, rated speed
    n_drawn = sum(np.isfinite(cb.wd_rad_s[:, j]).sum() >= 2 for j in range(cb.wd_rad_s.shape[1]))
    assert len(colours) == n_drawn  # one colour per drawn mode, none repeated
    labels = [h.get_label() for h in fig.legends[0].legend_handles]
    assert sum(lab.startswith("mode ") for lab in labels) == n_drawn
    assert plot_campbell(cb, fmax_cpm=2500.0).axes[0].get_ylim()[1] == pytest.approx(2500.0)
    plt.close("all")


def test_campbell_skips_branch_found_at_one_speed(cb):
    import dataclasses

    wd = np.array(cb.wd_rad_s)
    wd[1:, 0] = np.nan  # mode 0 found at the first speed only
    fig = plot_campbell(dataclasses.replace(cb, wd_rad_s=wd))
    labels = [h.get_label() for h in fig.legends[0].legend_handles]
    assert not any(lab.split(" ")[:2] == ["mode", "0"] for lab in labels)
    assert not any(t.get_text().startswith("0") and t.get_text()[1:] in ("", "h", "v") for t in fig.axes[0].texts)
    plt.close("all")


def test_stability_chart_fig_and_single_axis(chart, demo):
    fig = plot_stability_chart(chart, rated_rpm=3000.0)
    assert isinstance(fig, matplotlib.figure.Figure) and len(fig.axes) == len(chart.mechanisms)
    one = model.stability_chart(demo, np.linspace(1000.0, 4000.0, 5) * RPM, mechanisms=("velocity",))
    ax = plt.figure().subplots()
    assert plot_stability_chart(one, ax=ax) is ax.figure and ax.lines
    with pytest.raises(ValueError, match="pass fig="):
        plot_stability_chart(chart, ax=ax)
    plt.close("all")


def test_to_frame_of_chart_and_campbell(chart, cb):
    df = chart.to_frame()
    n_mech, ns, m = chart.h_star.shape
    assert len(df) == n_mech * ns * m
    row = df[(df["mechanism"] == chart.mechanisms[-1]) & (df["mode"] == 0)].iloc[2]
    assert row["h_star"] == pytest.approx(chart.h_star[-1, 2, 0], nan_ok=True)
    assert row["speed_rpm"] == pytest.approx(chart.speeds_rad_s[2] / RPM)
    dc = cb.to_frame()
    ns, k = cb.wd_rad_s.shape
    assert len(dc) == ns * k
    sel = dc[(dc["mode"] == 1)]
    np.testing.assert_allclose(sel["frequency_cpm"], cb.wd_rad_s[:, 1] / RPM)
    np.testing.assert_allclose(sel["damping_ratio"], cb.damping_ratio[:, 1])


def test_report_figures_take_ax_and_fig():
    from monitor.apps.report import figures

    base = {"speeds_rpm": [1000, 2000, 3000], "h_star": [3.0, 2.0, 1.0], "h": [0.5, 1.0, 2.0]}
    ax = plt.figure().subplots()
    assert figures.whatif_chart(base, [], 3000.0, "t", ax=ax) is ax.figure
    fig = plt.figure()
    t = 1.75e9 + np.arange(100.0) * 60
    Z = (10 + 2 * np.exp(1j * np.arange(100) / 20))[:, None]
    out = figures.polar_plots(["A"], t, Z, np.ones(100, bool), [], [], t[0], angles={"A": 90.0}, fig=fig)
    assert out is fig
    pts = [c for c in fig.axes[0].collections if len(c.get_offsets()) == 100][0].get_offsets()
    w = pts[:, 0] + 1j * pts[:, 1]
    np.testing.assert_allclose(w, 2 * Z[:, 0] * 1j)  # radius A_pp, turned by the probe angle (Bently)
    plt.close("all")


def test_model_chart_prints_the_rated_row_once_and_aligned(capsys):
    from monitor import cli

    assert cli.main(["model", "chart", "demo_sr", "--speeds", "1000,3600,4000"]) == 0
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.strip()[:4].isdigit()]
    assert [ln.split()[0] for ln in lines] == ["1000", "3600", "4000"]
    assert lines[1].rstrip().endswith("<- rated")
    cols = [ln.index("(") for ln in lines]  # the first value's direction mark sits in the same column
    assert len(set(cols)) == 1
