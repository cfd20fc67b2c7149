"""Plots carry the series they were given (read back from the axes, not from pixels)."""

from matplotlib.collections import PolyCollection

from resvla.common import plots


def _curves():
    a = [{"step": s, "success": v, "ci_low": v - 0.1, "ci_high": v + 0.1} for s, v in [(300, 0.5), (100, 0.2), (200, 0.4)]]
    b = [{"step": s, "success": v, "ci_low": v - 0.1, "ci_high": v + 0.1} for s, v in [(100, 0.1), (200, 0.3)]]
    return {"ResVLA": a, "π0-style": b}


def test_success_vs_step_lines_per_policy_sorted_by_step(tmp_path):
    path = tmp_path / "curve.png"
    fig = plots.success_vs_step(_curves(), path)
    ax = fig.axes[0]
    lines = {line.get_label(): line for line in ax.get_lines()}
    assert set(lines) == {"ResVLA", "π0-style"}
    assert list(lines["ResVLA"].get_xdata()) == [100, 200, 300]
    assert list(lines["ResVLA"].get_ydata()) == [0.2, 0.4, 0.5]
    assert list(lines["π0-style"].get_xdata()) == [100, 200]
    assert sum(isinstance(c, PolyCollection) for c in ax.collections) == 2  # one CI band each
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def _nfe_rows():
    rows = []
    for label, nfes in [("ResVLA", [1, 4]), ("π0-style", [1, 4, 10])]:
        for n in nfes:
            rows.append({"label": label, "nfe": n, "success": 0.5 + 0.01 * n, "ci_low": 0.4, "ci_high": 0.7,
                         "ms_per_chunk": 2.0 * n})
    return rows


def test_nfe_figure_bars_and_latency_lines(tmp_path):
    path = tmp_path / "nfe.png"
    fig = plots.nfe_figure(_nfe_rows(), path)
    ax, lat = fig.axes
    bars = {c.get_label(): [p.get_height() for p in c.patches] for c in ax.containers if hasattr(c, "patches")}
    assert bars == {"ResVLA success": [0.51, 0.54], "π0-style success": [0.51, 0.54, 0.6]}
    assert [t.get_text() for t in ax.get_xticklabels()] == ["1", "4", "10"]
    lines = {line.get_label(): line for line in lat.get_lines()}
    assert set(lines) == {"ResVLA latency", "π0-style latency"}
    assert list(lines["π0-style latency"].get_ydata()) == [2.0, 8.0, 20.0]
    assert list(lines["ResVLA latency"].get_xdata()) == [0, 1]  # positions of NFE 1 and 4
    assert path.stat().st_size > 1000


def test_bar_figure_draws_the_reference_line():
    rows = [{"label": "a", "success": 0.8, "ci_low": 0.7, "ci_high": 0.9},
            {"label": "b", "success": 0.3, "ci_low": 0.2, "ci_high": 0.4}]
    fig = plots.bar_figure(rows, reference=0.25)
    ax = fig.axes[0]
    bars = [c for c in ax.containers if hasattr(c, "patches")]
    assert [p.get_height() for p in bars[0].patches] == [0.8, 0.3]
    assert any(list(line.get_ydata()) == [0.25, 0.25] for line in ax.get_lines())


def test_bar_figure_shows_each_training_seed_as_a_dot():
    from matplotlib.collections import PathCollection

    rows = [{"label": "a", "success": 0.8, "ci_low": 0.7, "ci_high": 0.9, "seed_rates": [0.7, 0.9, 0.8]},
            {"label": "b", "success": 0.3, "ci_low": 0.2, "ci_high": 0.4, "seed_rates": [0.3]}]  # one seed: no dot
    ax = plots.bar_figure(rows).axes[0]
    (dots,) = [c for c in ax.collections if isinstance(c, PathCollection)]  # the whiskers are a LineCollection
    assert sorted(dots.get_offsets()[:, 1].tolist()) == [0.7, 0.8, 0.9]
    assert all(-0.5 < x < 0.5 for x in dots.get_offsets()[:, 0])  # on bar a
    assert "one training seed" in [t.get_text() for t in ax.get_legend().get_texts()]
