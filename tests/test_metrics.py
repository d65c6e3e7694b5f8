"""metrics.csv rows, running averages, the plot and the GIF writer."""
import numpy as np
import pytest
from PIL import Image

import minihil  # noqa: F401
from minihil.metrics import EPISODE_COLUMNS, EpisodeLog, plot_curves, read_csv, write_gif


def fill(log, n=25):
    """Episodes: every third fails; lengths 10 + i steps; i % 5 intervened steps."""
    for i in range(n):
        log.add(step=100 * (i + 1), success=(i % 3 != 0), length=10 + i, intervened_steps=i % 5)


def test_rows_and_running_averages_over_20_episodes(tmp_path):
    log = EpisodeLog(tmp_path / "metrics.csv", dt=0.1)
    fill(log)
    last = log.rows[-1]
    window = range(5, 25)  # the last 20 episodes
    success = [float(i % 3 != 0) for i in window]
    cycle = [(10 + i) * 0.1 for i in window if i % 3 != 0]
    rate = [(i % 5) / (10 + i) for i in window]
    assert last["episode"] == 25 and last["step"] == 2500
    assert last["avg20/success"] == pytest.approx(np.mean(success))
    assert last["avg20/cycle_time_s"] == pytest.approx(np.mean(cycle))  # successes only
    assert last["avg20/intervention_rate"] == pytest.approx(np.mean(rate))
    assert log.rows[0]["episode/cycle_time_s"] is None  # episode 1 (i=0) failed: no cycle time
    assert log.rows[0]["avg20/cycle_time_s"] is None
    assert log.rows[1]["episode/cycle_time_s"] == pytest.approx(1.1)


def test_csv_round_trip_and_restore(tmp_path):
    log = EpisodeLog(tmp_path / "metrics.csv", dt=0.1)
    fill(log)
    log.write()
    header = (tmp_path / "metrics.csv").read_text().splitlines()[0]
    assert header.split(",") == EPISODE_COLUMNS
    rows = read_csv(tmp_path / "metrics.csv")
    assert len(rows) == 25 and rows[0]["episode/cycle_time_s"] is None  # empty cell for a failure
    # Restoring the first 22 rows and adding the last 3 again gives the same file.
    again = EpisodeLog(tmp_path / "again.csv", dt=0.1)
    again.restore(rows[:22])
    for i in range(22, 25):
        again.add(step=100 * (i + 1), success=(i % 3 != 0), length=10 + i, intervened_steps=i % 5)
    again.write()
    assert (tmp_path / "again.csv").read_text() == (tmp_path / "metrics.csv").read_text()


def test_bad_episode_length_is_refused(tmp_path):
    with pytest.raises(ValueError, match="length"):
        EpisodeLog(tmp_path / "m.csv", dt=0.1).add(step=0, success=True, length=0, intervened_steps=0)


def test_plot_draws_each_curve(tmp_path):
    log = EpisodeLog(tmp_path / "metrics.csv", dt=0.1)
    fill(log)
    plot_curves(tmp_path / "curves.png", log.rows, title="test", size=(600, 200))
    img = np.asarray(Image.open(tmp_path / "curves.png").convert("RGB"))
    assert img.shape == (220, 600, 3)
    blue = (img[..., 2] > 200) & (img[..., 0] < 80)
    for panel in range(3):  # every panel holds a line
        assert blue[:, panel * 200:(panel + 1) * 200].sum() > 20
    plot_curves(tmp_path / "empty.png", [])  # no episodes yet: empty axes, no error


def test_gif_has_every_frame(tmp_path):
    frames = [np.full((8, 12, 3), 40 * i, np.uint8) for i in range(5)]
    write_gif(tmp_path / "a.gif", frames, fps=10)
    gif = Image.open(tmp_path / "a.gif")
    assert gif.n_frames == 5 and gif.size == (12, 8)
    with pytest.raises(ValueError):
        write_gif(tmp_path / "b.gif", [])
