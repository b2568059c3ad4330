"""Run outputs: TUM time stamps at full precision, the map legend's reference label."""

from __future__ import annotations

import numpy as np

from cmlkernel import outputs
from cmlkernel.outputs import read_tum, write_tum


def test_tum_epoch_stamps_keep_milliseconds(tmp_path):
    """UTIAS-style epoch stamps 1 ms apart: every one reads back distinct and exact (nine
    significant digits would leave tens-of-seconds steps)."""
    rng = np.random.default_rng(3)
    t = 1248272272.841 + np.cumsum(rng.integers(1, 40, 2345)) * 1e-3
    poses = np.column_stack([rng.normal(size=(t.size, 2)), rng.uniform(-3, 3, t.size)])
    path = write_tum(tmp_path / "t.tum", t, poses)
    back, p = read_tum(path)
    assert np.unique(back).size == t.size
    assert np.array_equal(back, t)
    assert np.allclose(p[:, :2], poses[:, :2], rtol=1e-8, atol=1e-9)
    first = path.read_text().split()[0]
    assert len(first.split(".")[1]) >= 6  # at least %.6f


def test_tum_small_stamps_exact(tmp_path):
    """Stamps finer than a microsecond are written exactly too."""
    t = np.array([0.0, 1e-7, 0.1234567891, 5.5])
    back, _ = read_tum(write_tum(tmp_path / "s.tum", t, np.zeros((4, 3))))
    assert np.array_equal(back, t)


def test_map_legend_names_the_reference(tmp_path, monkeypatch):
    labels: list[str] = []

    def grab(fig, path, **kw):
        labels.extend(t.get_text() for ax in fig.axes for t in ax.get_legend().get_texts())
        import matplotlib.pyplot as plt

        plt.close(fig)
        return path

    monkeypatch.setattr(outputs, "save_figure", grab)
    traj = np.column_stack([np.arange(5.0), np.zeros(5), np.zeros(5)])
    outputs.plot_map(tmp_path / "m.png", est_traj=traj, true_traj=traj,
                     true_label="reference trajectory (corrected poses)")
    assert "reference trajectory (corrected poses)" in labels
    assert not any("true" in s for s in labels)
