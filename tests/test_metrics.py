"""metrics.csv rows, running averages, the plot and the GIF writer."""
import numpy as np
import pytest
from PIL import Image

import minihil  # noqa: F401
from minihil.metrics import (EPISODE_COLUMNS, LEARNER_COLUMNS, EpisodeLog, LearnerLog, annotate, nice_ticks,
                             plot_curves, read_csv, write_gif)
from minihil.runfolder import read_rows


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


def test_plot_draws_each_curve_with_ticks_grid_and_the_evaluation(tmp_path):
    log = EpisodeLog(tmp_path / "metrics.csv", dt=0.1)
    fill(log)
    plot_curves(tmp_path / "curves.png", log.rows, title="test", size=(900, 300),
                evaluation={"success_rate": 0.5, "mean_cycle_time_s": 2.0, "eval_trials": 10,
                            "env_transitions": 2500})
    img = np.asarray(Image.open(tmp_path / "curves.png").convert("RGB")).astype(int)
    assert img.shape[1] == 900 and img.shape[0] > 300  # title and the explanation lines around the panels
    blue = (img[..., 2] > 200) & (img[..., 0] < 80) & (img[..., 1] < 80)
    red = (img[..., 0] > 180) & (img[..., 1] < 60) & (img[..., 2] < 60)
    red[:32] = False  # (the legend, in the title line)
    grid = (img[..., 0] == 225) & (img[..., 1] == 225) & (img[..., 2] == 225)
    for panel in range(3):  # every panel holds a line and a grid
        cols = slice(panel * 300, (panel + 1) * 300)
        assert blue[:, cols].sum() > 20 and grid[:, cols].sum() > 200
    assert red[:, :300].sum() > 30 and red[:, 300:600].sum() > 30  # the evaluation marked
    assert red[:, 600:].sum() == 0  # (not on the intervention panel)
    plot_curves(tmp_path / "empty.png", [])  # no episodes yet: empty axes, no error


def test_nice_ticks():
    assert nice_ticks(0, 1) == [0, 0.2, 0.4, 0.6, 0.8, 1.0]
    assert nice_ticks(0, 3000, 4) == [0, 1000, 2000, 3000]
    assert nice_ticks(0, 4.6, cover=True)[-1] >= 4.6 and nice_ticks(0, 4.6)[-1] <= 4.6


def test_learner_log_rows_are_means_over_the_interval(tmp_path):
    log = LearnerLog(tmp_path / "learner.csv")
    log.add({"loss/critic": 1.0, "alpha": 0.1}, n_updates=2, n_transitions=10)
    log.add({"loss/critic": 4.0, "alpha": 0.4}, n_updates=1, n_transitions=10)
    row = log.row(step=20, updates=3)
    assert row["loss/critic"] == pytest.approx(2.0) and row["alpha"] == pytest.approx(0.2)
    assert row["updates_per_transition"] == pytest.approx(3 / 20) and row["q/mean"] is None
    log.add({}, n_updates=0, n_transitions=5)  # before learning starts: empty cells, utd 0
    assert log.row(step=25, updates=3)["updates_per_transition"] == 0.0
    rows = read_rows(tmp_path / "learner.csv", LEARNER_COLUMNS)
    assert [r["step"] for r in rows] == [20, 25] and rows[0]["loss/critic"] == pytest.approx(2.0)


def test_annotate_draws_on_the_frame():
    frame = np.full((120, 160, 3), 128, np.uint8)
    out = annotate(frame, "step 7  success", good=True)
    assert out.shape == frame.shape and (out[:12] != 128).any() and (out[60:] == 128).all()


def test_gif_has_every_frame(tmp_path):
    frames = [np.full((8, 12, 3), 40 * i, np.uint8) for i in range(5)]
    write_gif(tmp_path / "a.gif", frames, fps=10)
    gif = Image.open(tmp_path / "a.gif")
    assert gif.n_frames == 5 and gif.size == (12, 8)
    with pytest.raises(ValueError):
        write_gif(tmp_path / "b.gif", [])


def test_progress_lines_come_at_least_every_interval_with_elapsed_and_eta(monkeypatch, capsys):
    from minihil import progress
    now = {"t": 1000.0}
    monkeypatch.setattr(progress.time, "time", lambda: now["t"])
    ticker = progress.Ticker("eval", 100, "episodes")
    for done in range(1, 41):
        now["t"] += 1.0  # one episode a second
        ticker.update(done, "x")
    lines = capsys.readouterr().out.splitlines()
    assert progress.EVERY_S == 8.0  # due after 8 s, so a loop that calls every <= 2 s prints every <= 10 s
    assert len(lines) == 5  # at 8, 16, 24, 32 and 40 s
    assert lines[0] == "eval: 8/100 episodes | elapsed 0:08 | ETA 1:32 | x"
    gaps = np.diff([int(line.split("elapsed 0:")[1][:2]) for line in lines])
    assert gaps.max() <= 10
    assert progress.clock(3725) == "1:02:05"


def test_unconfirmed_successes_of_a_learned_reward_warn_once(tmp_path):
    """A policy fooling its reward classifier: episodes the classifier ended on a success that the
    simulator calls failures. The running share shows in the progress line; at half of the last
    20 a warning says so, once."""
    log = EpisodeLog(tmp_path / "metrics.csv", dt=0.1)
    for i in range(20):  # 14 of 20 (0.7): flip's honest classifier reaches 12 (metrics.py)
        log.add(step=i + 1, success=i < 6, length=1, intervened_steps=0, rewarded=True)
    assert log.unconfirmed.mean() == 14 / 20 and log.fooled_warning() is None
    log.add(step=21, success=False, length=1, intervened_steps=0, rewarded=True)  # 15 of the last 20
    warning = log.fooled_warning()
    assert "15 of the last 20 episodes" in warning and "--hard-policy" in warning
    log.add(step=22, success=False, length=1, intervened_steps=0, rewarded=True)
    assert log.fooled_warning() is None  # once a run
    honest = EpisodeLog(tmp_path / "m2.csv", dt=0.1)
    for i in range(40):  # missed successes and unrewarded failures are not "unconfirmed"
        honest.add(step=i + 1, success=i % 2 == 0, length=1, intervened_steps=0, rewarded=False)
    assert honest.unconfirmed.mean() == 0 and honest.fooled_warning() is None
    env_reward = EpisodeLog(tmp_path / "m3.csv", dt=0.1)
    for i in range(40):  # the simulator's reward: nothing to confirm
        env_reward.add(step=i + 1, success=False, length=1, intervened_steps=0)
    assert env_reward.unconfirmed.mean() is None and env_reward.fooled_warning() is None


def test_log_episodes_reads_the_classifier_end_from_the_last_reward(tmp_path, capsys):
    from types import SimpleNamespace
    from minihil.loop import log_episodes, progress_text
    message = {"done": np.array([False, False, True]), "reward": np.array([0, 0, 1], np.float32),
               "episode/success": np.array([False]), "episode/length": np.array([3]),
               "episode/intervened_steps": np.array([0])}
    for reward, expected in (("classifier", 1.0), ("env", None)):
        run = SimpleNamespace(cfg=SimpleNamespace(reward=reward, task="flip"), dir="runs/x",
                              log=EpisodeLog(tmp_path / f"{reward}.csv", dt=0.1))
        for k in range(20):
            log_episodes(run, message, 3 * (k + 1))
        assert run.log.unconfirmed.mean() == expected and len(run.log.rows) == 20
        line = progress_text(SimpleNamespace(episodes=20), SimpleNamespace(updates=0), run.log, {})
        assert ("unconfirmed(20) 1.00" in line) == (reward == "classifier"), line
    out = capsys.readouterr().out
    assert out.count("the policy may be fooling its classifier") == 1, out
    assert "--task flip --hard-examples --hard-policy runs/x" in out, out
