"""HG-DAgger (minihil/hgdagger.py): the gate, the budget, and a tiny run matched to a tiny HIL-SERL run."""
import numpy as np
import pytest

from minihil import hgdagger, runfolder
from minihil import train as T
from minihil.metrics import EPISODE_COLUMNS


class ConstantExpert:
    def __init__(self, action):
        self.action = np.asarray(action, np.float32)

    def reset(self):
        pass

    def act(self, env, obs):
        return self.action


def test_episode_budget_keeps_the_total_at_the_reference_and_caps_each_episode():
    assert hgdagger.episode_budget(target_cumulative=30, used=10, cap=50) == 20
    assert hgdagger.episode_budget(target_cumulative=30, used=10, cap=5) == 5
    assert hgdagger.episode_budget(target_cumulative=10, used=12, cap=5) == 0  # never negative


def test_gate_takes_over_when_off_course_and_never_exceeds_its_budget():
    human = hgdagger.GatedHuman(ConstantExpert([1.0, 1.0]), off_course=0.25, max_steps=3)
    human.reset()
    human.budget = 4
    on_course = np.array([1.0, 1.0], np.float32)
    off_course = np.array([-1.0, -1.0], np.float32)
    assert human.intervene(None, {}, on_course) is None                       # on course: no takeover
    taken = [human.intervene(None, {}, off_course) is not None for _ in range(10)]
    assert taken == [True] * 4 + [False] * 6                                   # 3 steps, then 1 more: budget 4
    assert human.budget == 0


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """A tiny HIL-SERL run whose scripted human takes over at every off-course step (threshold 0)."""
    out = tmp_path_factory.mktemp("hgd") / "ref"
    cfg = T.TrainConfig(task="insert", obs="state", steps=150, demos=2, hidden=16, batch_size=16, num_qs=2,
                        utd=0.5, eval_trials=0, gif=False, out=str(out), itv_off_course=0.0, itv_p_start=1.0,
                        learning_starts=50, bc_steps=5)
    T.train(cfg)
    return out


def test_same_episodes_and_interventions_as_the_reference_and_retrains_on_exactly_demos_plus_corrections(
        reference, tmp_path, monkeypatch):
    from minihil import bc
    calls = []
    real = bc.train_bc

    def spy(obs, actions, **kw):
        calls.append(({k: np.array(v) for k, v in obs.items()}, np.array(actions)))
        return real(obs, actions, **kw)
    monkeypatch.setattr(bc, "train_bc", spy)
    out = tmp_path / "hgd"
    summary = hgdagger.train_hgdagger(hgdagger.HGDAggerConfig(reference=str(reference), out=str(out),
                                                              retrain_every=1, bc_steps=5, eval_trials=2))
    ref = hgdagger.reference_budget(str(reference))
    rows = runfolder.read_rows(str(out / "metrics.csv"), EPISODE_COLUMNS)
    assert len(rows) == ref["episodes"] == summary["episodes"]
    assert summary["intervention_transitions"] == int(ref["intervened"].sum()) > 0
    assert summary["reference"]["intervention_transitions"] == int(ref["intervened"].sum())

    # The last retraining saw exactly the demos (the reference's, same seed) and every correction.
    cfg = ref["cfg"]
    env = T.make_env(cfg)
    keys = T.policy_keys(env.observation_space, cfg.obs)
    rngs = T.make_rngs(cfg.seed)
    demos = T.collect_demos(env, T.make_expert(cfg, rngs["demo"]), cfg.demos, rngs["demo"], keys)[0]
    env.close()
    visited = runfolder.load_npz(str(out / hgdagger.VISITED))
    itv = visited["intervened"]
    assert int(itv.sum()) == summary["intervention_transitions"]
    obs, actions = calls[-1]
    n_demo = sum(len(ep["action"]) for ep in demos)
    assert len(actions) == n_demo + int(itv.sum())
    for k in keys:
        expected = np.concatenate([ep["obs"][k] for ep in demos] + [visited[f"obs/{k}"][itv]])
        np.testing.assert_array_equal(obs[k], expected)
    np.testing.assert_array_equal(actions[:n_demo], np.concatenate([ep["action"] for ep in demos]))
    np.testing.assert_array_equal(actions[n_demo:], visited["action"][itv])  # the human's executed actions
    assert len(calls) == 1 + ref["episodes"]  # the first BC, then once per episode (retrain_every 1)
    assert (out / "eval.json").exists() and (out / "bc_policy.npz").exists()


def test_a_reference_that_is_not_a_hilserl_run_is_refused(tmp_path):
    with pytest.raises(ValueError, match="config.json"):
        hgdagger.train_hgdagger(hgdagger.HGDAggerConfig(reference=str(tmp_path), out=str(tmp_path / "o")))
    assert hgdagger.main(["--reference", str(tmp_path / "nowhere")]) == 1


def test_a_failed_hgdagger_run_leaves_no_files_and_a_finished_one_is_not_told_to_resume(reference, tmp_path,
                                                                                        monkeypatch, capsys):
    """Review findings 14, 15: a failure before the policy is saved removes config.json and the
    rest, so the same command works again; a second run into the finished folder is told
    --overwrite (hgdagger has no --resume)."""
    from minihil import bc
    out = tmp_path / "hgd"
    argv = ["--reference", str(reference), "--out", str(out), "--bc-steps", "5", "--eval-trials", "0"]

    def broken(*a, **kw):
        raise ValueError("BC failed (test)")
    monkeypatch.setattr(bc, "train_bc", broken)
    assert hgdagger.main(argv) == 1
    assert "BC failed" in capsys.readouterr().err
    assert not out.exists() or runfolder.holds_run(str(out)) == []
    monkeypatch.undo()
    assert hgdagger.main(argv) == 0 and (out / "bc_policy.npz").is_file()
    capsys.readouterr()
    assert hgdagger.main(argv) == 1
    err = capsys.readouterr().err
    assert "already holds a run" in err and "--overwrite" in err and "--resume" not in err
