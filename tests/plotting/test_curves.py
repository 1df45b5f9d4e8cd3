"""The learning-curve figures stay readable with every algorithm: one colour each, the
peers dashed, and more than seven algorithms split into two panels that both carry the
references."""

import matplotlib

matplotlib.use("Agg")

from torch_pepper.names import ALGORITHMS, COMPARISON, PEERS  # noqa: E402
from torch_pepper.plotting import COLORS, plot_curves  # noqa: E402
from torch_pepper.plotting.curves import PANEL_LIMIT, REFERENCES, _panels  # noqa: E402


def test_every_algorithm_has_its_own_colour():
    assert set(ALGORITHMS) <= set(COLORS)
    assert len({COLORS[a] for a in ALGORITHMS}) == len(ALGORITHMS)


def test_many_algorithms_split_into_panels_with_the_references(tmp_path):
    assert _panels(list(COMPARISON)) == [("", list(COMPARISON))]
    panels = _panels(list(ALGORITHMS))
    assert len(panels) == 2 and all(len(names) <= PANEL_LIMIT + len(REFERENCES) for _, names in panels)
    drawn = {a for _, names in panels for a in names}
    assert drawn == set(ALGORITHMS)
    assert set(PEERS) <= set(panels[1][1]) and not set(PEERS) & set(panels[0][1])
    assert all(r in names for r in REFERENCES for _, names in panels)
    curve = {"return_mean": [0.0, 1.0, 2.0], "return_std": [0.0, 0.1, 0.2]}
    results = {"task": "arm", "config": {"trials": 2, "rollouts": 4, "elites": None},
               "algorithms": {a: curve for a in ALGORITHMS}}
    plot_curves(results, tmp_path / "curves.png")
    assert (tmp_path / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
