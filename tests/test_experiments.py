"""The Table 1(b) runner (minihil/experiments.py): every cell, skipping finished ones, resuming a half-finished one."""
import json
import os

import pytest

from minihil import experiments as X
from minihil import plot


def tiny(out, **kw):
    return X.TableConfig(task="insert", obs="state", steps=220, eval_trials=2, demos=2, bc_demos=2, hidden=16,
                         batch_size=16, bc_steps=5, retrain_every=2, checkpoints=2, out=str(out), **kw)


@pytest.fixture(scope="module")
def table(tmp_path_factory):
    out = tmp_path_factory.mktemp("table") / "t"
    results = X.run_table(tiny(out), [0])
    return out, results


def test_every_cell_has_a_run_folder_and_the_results_name_them_all(table):
    out, results = table
    for cell in X.CELLS:
        assert (out / cell / "seed0" / "eval.json").exists(), cell
        assert set(results["cells"][cell]["success_rate"]) >= {"mean", "std", "n"}
    md = (out / "results.md").read_text()
    for cell in X.ORDER:
        assert results["cells"][cell]["label"] in md
    assert json.loads((out / "results.json").read_text())["seeds"] == [0]
    assert (out / "learning_curves.png").stat().st_size > 5000
    # The cells differ as the table says.
    saved = {c: json.loads((out / c / "seed0" / "config.json").read_text())["train"] for c in X.CELLS}
    assert saved["hilserl"]["human"] == "scripted" and saved["hilserl"]["keep_checkpoints"]
    assert saved["no_itv"]["human"] == "none" and saved["no_itv"]["demos"] == 2
    assert saved["no_demo_no_itv"]["demos"] == 0 and saved["no_demo_no_itv"]["human"] == "none"
    assert saved["bc"]["algo"] == "bc"
    ref = json.loads((out / "hilserl" / "seed0" / "eval.json").read_text())
    hgd = json.loads((out / "hgdagger" / "seed0" / "eval.json").read_text())
    assert hgd["episodes"] == hgd["reference"]["episodes"] and hgd["reference"]["run"].endswith(os.path.join("hilserl", "seed0"))
    assert hgd["intervention_transitions"] <= ref["intervention_transitions"]


def test_finished_cells_are_skipped_and_left_as_they_were(table):
    out, _ = table
    cfg = X.resolve(tiny(out))
    stamps = {c: os.stat(out / c / "seed0" / "eval.json").st_mtime_ns for c in X.CELLS}
    assert [X.run_cell(cfg, c, 0) for c in X.CELLS] == ["skipped"] * len(X.CELLS)
    assert stamps == {c: os.stat(out / c / "seed0" / "eval.json").st_mtime_ns for c in X.CELLS}


def test_a_half_finished_cell_is_resumed_to_the_uninterrupted_result(table, tmp_path, monkeypatch):
    from minihil import loop
    out, _ = table
    cfg = X.resolve(tiny(tmp_path / "t"))
    real, calls = loop.checkpoint, []

    class Killed(Exception):
        pass

    def dies_after_the_second_checkpoint(run):
        real(run)
        calls.append(run.actor.steps)
        if len(calls) == 2:
            raise Killed
    monkeypatch.setattr(loop, "checkpoint", dies_after_the_second_checkpoint)
    with pytest.raises(Killed):
        X.run_cell(cfg, "hilserl", 0)
    monkeypatch.setattr(loop, "checkpoint", real)
    assert X.cell_status(X.cell_dir(cfg, "hilserl", 0), cfg.eval_trials) == "partial"
    assert X.run_cell(cfg, "hilserl", 0) == "resumed"
    cell = tmp_path / "t" / "hilserl" / "seed0"
    assert json.loads((cell / "config.json").read_text())["resumed"]
    assert (cell / "metrics.csv").read_bytes() == (out / "hilserl" / "seed0" / "metrics.csv").read_bytes()
    a = json.loads((cell / "eval.json").read_text())
    b = json.loads((out / "hilserl" / "seed0" / "eval.json").read_text())
    assert a["trials"] == b["trials"]


def test_a_folder_with_other_settings_is_refused(table):
    out, _ = table
    cfg = X.resolve(X.TableConfig(**{**vars(tiny(out)), "steps": 230}))
    with pytest.raises(ValueError, match="other settings.*steps"):
        X.run_cell(cfg, "no_itv", 0)


def test_the_command_line_and_the_seed_band(tmp_path, capsys):
    assert X.main(["table", "--seeds", "0", "0", "--out", str(tmp_path / "x")]) == 1
    assert "distinct seeds" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        X.main(["tabel"])
    mean, lo, hi = plot.seed_band([plot.step_curve([{"step": 10, "c": 0.2}, {"step": 20, "c": 0.6}], "c", [5, 10, 25]),
                                   plot.step_curve([{"step": 10, "c": 0.4}], "c", [5, 10, 25])])
    assert mean[0] != mean[0]  # NaN before the first episode
    assert mean[1] == pytest.approx(0.3) and mean[2] != mean[2]  # NaN after a seed's last episode (10)
    tail = plot.step_curve([{"step": 10, "c": 0.2}, {"step": 20, "c": 0.6}], "c", [15, 20, 25])
    assert tail[:2].tolist() == [0.2, 0.6] and tail[2] != tail[2]


def test_cells_runs_some_cells_and_the_results_wait_for_the_rest(table, tmp_path, capsys):
    out, _ = table
    with pytest.raises(ValueError, match="hgdagger is matched to the hilserl cell"):
        X.run_table(tiny(tmp_path / "t"), [0], cells=["hgdagger"])
    with pytest.raises(ValueError, match="--cells"):
        X.run_table(tiny(tmp_path / "t"), [0], cells=["dagger"])
    assert X.run_table(tiny(tmp_path / "t"), [0], cells=["bc"]) is None
    assert (tmp_path / "t" / "bc" / "seed0" / "eval.json").exists()
    assert not (tmp_path / "t" / "no_itv").exists() and not (tmp_path / "t" / "results.md").exists()
    assert "results.md not written" in capsys.readouterr().out
    # Every cell done (the module's table): a --cells command skips and writes the results.
    os.remove(out / "results.md")
    assert X.run_table(tiny(out), [0], cells=["no_itv"])["seeds"] == [0]
    assert (out / "results.md").exists()
