"""minihil.ray_roles and ray_cluster: the learner and two actors as Ray actors on a local Ray instance.

The Ray tests share one local instance (started here, shut down at the end) and are skipped only
where Ray is not installed (``pip install -e '.[ray]'``; ``.ci/run`` installs it). The first
tests need no Ray at all.
"""
import io
import json
import os
import sys
import time

import numpy as np
import pytest

from minihil import ray_cluster, ray_roles, runfolder, settings, train, wiring
from minihil.transport import FrameError, PROTOCOL, make_frame, read_frame

# A tiny state config: two small critics, few updates, no evaluation episodes to speak of.
TINY = ["--task", "flip", "--obs", "state", "--demos", "2", "--hidden", "16", "--num-qs", "2",
        "--batch-size", "16", "--utd", "0.2", "--learning-starts", "40", "--send-every", "10",
        "--sync-every", "20", "--no-gif", "--log-every", "100"]


def tiny_cfg(out, *more):
    cfg, _ = settings.parse_args(TINY + ["--out", str(out), *more])
    return settings.resolve(cfg)


# ---------------------------------------------------------------------------------------------
# Without Ray

def test_missing_ray_names_the_extra(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    with pytest.raises(ImportError, match=r"pip install -e '\.\[ray\]'"):
        ray_roles.import_ray()
    code = train.main(["--ray", "local"] + TINY + ["--steps", "50", "--out", "/nonexistent/never"])
    assert code == 1
    err = capsys.readouterr().err
    assert "pip install -e '.[ray]'" in err and "Traceback" not in err


def test_bad_ray_addresses_are_refused_quickly():
    for bad in ("nonsense", "host:", ":6379", "host:99999", "host:port"):
        with pytest.raises(ValueError, match="expected auto"):
            ray_cluster.check_ray_address(bad)
    t = time.monotonic()
    with pytest.raises(ValueError, match="cannot reach a Ray head"):
        ray_cluster.check_ray_address("127.0.0.1:1")  # nothing listens on port 1
    assert time.monotonic() - t < 10
    assert ray_cluster.check_ray_address("auto") == "auto"


def test_cut_batch_keeps_the_first_transitions_and_drops_the_cut_episode():
    T = 5
    message = {"obs/x": np.arange(T * 2, dtype=np.float32).reshape(T, 2), "action": np.ones((T, 3), np.float32),
               "reward": np.zeros(T, np.float32), "done": np.array([0, 0, 0, 0, 1], bool),
               "episode/success": np.array([True]), "episode/length": np.array([40]),
               "policy_version": np.array(3)}
    cut = ray_roles.cut_batch(message, 2)
    assert cut["obs/x"].tolist() == [[0, 1], [2, 3]] and cut["action"].shape == (2, 3)
    assert cut["episode/success"].shape == (0,) and cut["episode/length"].shape == (0,)
    assert int(cut["policy_version"]) == 3
    assert ray_roles.cut_batch(message, T) is message
    with pytest.raises(ValueError, match="0..5"):
        ray_roles.cut_batch(message, 6)


def test_actor_streams_differ_between_actors_and_restarts():
    draws = {(i, start): ray_roles.actor_rngs(0, i, start)["env"].integers(0, 2**31, 4).tolist()
             for i in (0, 1) for start in (0, 100)}
    assert len({tuple(v) for v in draws.values()}) == 4
    assert ray_roles.actor_rngs(0, 1, 0)["env"].integers(0, 2**31, 4).tolist() == draws[(1, 0)]  # same seed, same streams
    learner = wiring.make_rngs(0)["env"].integers(0, 2**31, 4).tolist()
    assert learner not in draws.values()


def _tiny_message(T: int) -> dict:
    return {"obs/x": np.zeros((T, 2), np.float32), "next_obs/x": np.zeros((T, 2), np.float32),
            "action": np.arange(T * 3, dtype=np.float32).reshape(T, 3), "reward": np.zeros(T, np.float32),
            "mask": np.ones(T, np.float32), "done": np.zeros(T, bool), "intervened": np.zeros(T, bool),
            "episode/success": np.zeros(0, bool), "episode/length": np.zeros(0, np.int64),
            "episode/intervened_steps": np.zeros(0, np.int64), "policy_version": np.array(1)}


def test_learner_counts_each_batch_once_and_takes_exactly_the_budget_without_ray():
    """The learner's bookkeeping, called in-process (Ray only carries these calls)."""
    learner = ray_roles.LearnerRole()
    ack = lambda data: read_frame(learner.push(data))  # noqa: E731
    welcome = read_frame(learner.hello(make_frame("hello", 0, None, "a")))
    assert welcome[1] == 0 and int(welcome[3]["session"]) == 1
    batch = lambda seq, T=10, who="a@1": make_frame("batch", seq, _tiny_message(T), who)  # noqa: E731
    _, seq, _, m = ack(batch(1))
    assert (seq, int(m["taken"]), bool(m["busy"])) == (1, 0, True)  # not serving yet: send it again later
    learner.steps, learner.state = 25, "serving"
    assert [int(ack(batch(1))[3]["taken"]) for _ in range(3)] == [10, 10, 10]  # a resend: same answer
    assert learner.accepted == 10 and learner.duplicates == 2 and learner._queue.qsize() == 1
    with pytest.raises(FrameError, match="skipped"):
        learner.push(batch(3))
    assert int(ack(batch(2))[3]["taken"]) == 10
    _, _, _, last = ack(batch(3))                   # the budget's last batch is cut to fit
    assert int(last["taken"]) == 5 and bool(last["stop"]) and learner.accepted == 25
    queued = [learner._queue.get_nowait() for _ in range(3)]
    assert [len(q["action"]) for q in queued] == [10, 10, 5]
    assert int(ack(batch(4))[3]["taken"]) == 0      # beyond the budget: nothing taken
    read_frame(learner.hello(make_frame("hello", 0, None, "a")))  # a restarted "a": session 2
    with pytest.raises(FrameError, match="replaced"):
        learner.push(batch(5, who="a@1"))
    assert learner.stale == 1 and learner.accepted == 25


# ---------------------------------------------------------------------------------------------
# On a local Ray instance

@pytest.fixture(scope="module")
def ray():
    ray = pytest.importorskip("ray")
    # A new local instance (address="local": not a cluster this machine may have joined), with three
    # logical CPUs: the learner and two actors ask for one each (Ray counts, not measures).
    ray.init(address="local", num_cpus=3, include_dashboard=False, log_to_driver=False, configure_logging=False)
    yield ray
    ray.shutdown()


def test_two_actors_feed_one_learner_and_write_a_run_folder(ray, tmp_path):
    out = tmp_path / "run"
    cfg = tiny_cfg(out, "--steps", "200", "--eval-trials", "1")
    driver = ray_cluster.Driver(ray, cfg, TINY + ["--steps", "200"], 2, timeout=60.0, restarts=0, log=lambda *a, **k: None)
    try:
        summary = driver.wait()
    finally:
        driver.close()
    assert summary["env_transitions"] == 200 and summary["updates"] > 0
    assert sorted(driver.results) == [0, 1] and not driver.events
    taken = [driver.results[i]["taken"] for i in (0, 1)]
    assert sum(taken) == 200 and min(taken) > 0  # both actors fed the learner
    # The final checkpoint's RL buffer holds exactly the acknowledged transitions: as many, and the
    # same actions (a duplicate or a lost batch would change the sum).
    rl = runfolder.load_npz(os.path.join(out, runfolder.CHECKPOINT, "rl_buffer.npz"))
    assert rl["action"].shape[0] == 200
    acked_sum = sum(driver.results[i]["action_sum"] for i in (0, 1))
    assert np.isclose(rl["action"].astype(np.float64).sum(), acked_sum, rtol=0, atol=1e-3)
    for name in (runfolder.CONFIG, runfolder.METRICS, runfolder.LEARNER, runfolder.EVAL, runfolder.POLICY):
        assert os.path.isfile(os.path.join(out, name)), name
    config = runfolder.read_json(os.path.join(out, runfolder.CONFIG))
    assert config["train"]["steps"] == 200
    # The folder is a run folder like any other: a one-process --resume continues it.
    assert train.main(["--resume", str(out), "--steps", "220", "--eval-trials", "0"]) == 0
    state = runfolder.read_json(os.path.join(out, runfolder.CHECKPOINT, runfolder.STATE))
    assert state["counters"]["env_transitions"] == 220


def _batch(steps):
    """A real TransitionBatch of the tiny config's env (random actions, no learner needed)."""
    from minihil.actor import Actor
    from minihil.hil import NoHuman
    cfg = tiny_cfg("/unused")
    env = wiring.make_env(cfg)
    keys = wiring.policy_keys(env.observation_space, cfg.obs)
    actor = Actor(env, NoHuman(), None, None, keys, ray_roles.actor_rngs(0, 9, 0), random_steps=10**9)
    message = actor.collect(steps)
    env.close()
    return message


def _get(ray, ref):
    return ray.get(ref, timeout=60)


def _status(ray, learner):
    _, received, _, message = read_frame(_get(ray, learner.status.remote()))
    return {k: (v.item() if v.ndim == 0 else v.tolist()) for k, v in message.items()}


def test_resends_counted_once_bad_frames_refused_and_a_killed_actor_leaves_the_learner_going(ray, tmp_path):
    cfg = tiny_cfg(tmp_path / "run", "--steps", "100000", "--learning-starts", "100000", "--eval-trials", "0")
    learner = ray.remote(ray_roles.LearnerRole).options(**ray_cluster.learner_options(ray, 3)).remote()
    run_ref = learner.run.remote(ray_roles.config_to_json(cfg), json.dumps(TINY))
    deadline = time.monotonic() + 60
    while _status(ray, learner)["state"] != "serving":
        assert time.monotonic() < deadline, "the learner never started serving"
        time.sleep(0.2)

    # ---- by hand: a hello, a batch, the same batch again ----
    welcome = read_frame(_get(ray, learner.hello.remote(make_frame("hello", 0, None, "hand"))))
    assert welcome[0] == "welcome" and welcome[1] == 0
    message = _batch(10)
    T = len(message["action"])
    frame = make_frame("batch", 1, message, "hand@1")
    for _ in range(2):  # a resend (after a lost ack, say) is acknowledged the same and counted once
        kind, seq, _, ack = read_frame(_get(ray, learner.push.remote(frame)))
        assert (kind, seq, int(ack["taken"]), bool(ack["busy"])) == ("ack", 1, T, False)
    status = _status(ray, learner)
    assert status["accepted"] == T and status["duplicates"] == 1

    # ---- malformed frames: refused, each to its sender, and the learner keeps serving ----
    bad = {"garbage": b"\x00garbage", "truncated": frame[: len(frame) // 2], "not bytes": {"action": 1},
           "a params frame": make_frame("params", 1, None, "hand@1"),
           "skipped batches": make_frame("batch", 5, message, "hand@1"),
           "no session": make_frame("batch", 2, message, "hand"),
           "an old session": make_frame("batch", 2, message, "hand@0")}
    key = next(k for k in message if k.startswith("obs/"))  # a batch the learner cannot take in
    bad["an observation of another shape"] = make_frame("batch", 2, {**message, key: np.zeros((T, 3, 3), np.float32)},
                                                        "hand@1")
    arrays = dict(np.load(io.BytesIO(frame), allow_pickle=False))
    arrays["frame/protocol"] = np.array(PROTOCOL + 1, np.int64)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    bad["wrong version"] = buf.getvalue()
    for name, data in bad.items():
        with pytest.raises(FrameError):
            _get(ray, learner.push.remote(data))
    status = _status(ray, learner)
    assert status["refused"] + status["stale"] == len(bad) and status["stale"] == 1 and status["accepted"] == T
    kind, seq, _, ack = read_frame(_get(ray, learner.push.remote(make_frame("batch", 2, message, "hand@1"))))
    assert (seq, int(ack["taken"])) == (2, T)  # still serving

    # ---- two Ray actors feed it; one is killed (restarted by Ray, then for good); the learner goes on ----
    remote_actor = ray.remote(ray_roles.ActorRole).options(num_cpus=1, max_restarts=1, max_task_retries=0)
    actors = [remote_actor.remote(ray_roles.config_to_json(cfg), i, 30.0) for i in range(2)]
    refs = [a.run.remote(learner) for a in actors]

    def taken():
        s = _status(ray, learner)
        return dict(zip(s["actors"], s["actors/taken"]))

    def wait_for(condition, what):
        deadline = time.monotonic() + 60
        while not condition(taken()):
            assert time.monotonic() < deadline, f"{what}: {taken()}"
            time.sleep(0.2)

    wait_for(lambda t: min(t.get("actor-0", 0), t.get("actor-1", 0)) > 0, "the actors never both pushed")
    ray.kill(actors[0], no_restart=False)  # Ray restarts it; its run is started again by hand here
    with pytest.raises(ray.exceptions.RayActorError):
        _get(ray, refs[0])
    first_life = taken()["actor-0"]
    deadline = time.monotonic() + 60
    while True:  # calls fail (ActorUnavailableError) until the restart is complete
        try:
            _get(ray, actors[0].ping.remote())
            break
        except ray.exceptions.RayActorError:
            assert time.monotonic() < deadline, "the killed actor was never restarted"
    refs[0] = actors[0].run.remote(learner)
    wait_for(lambda t: t["actor-0"] > first_life + 50, "the restarted actor did not feed the learner again")
    assert _status(ray, learner)["refused"] == len(bad) - 1  # it went on numbering its batches, nothing refused
    ray.kill(actors[0], no_restart=True)
    with pytest.raises(ray.exceptions.RayActorError):
        _get(ray, refs[0])
    # a push the actor sent just before the kill may still be on its way to the learner's threads
    # (CI saw one land: 232 -> 237): let it land, while the survivor goes on, before counting
    settle = taken()
    time.sleep(1.0)
    wait_for(lambda t: t["actor-1"] >= settle["actor-1"] + 20, "the learner stopped taking batches after a kill")
    before = taken()
    wait_for(lambda t: t["actor-1"] >= before["actor-1"] + 50, "the learner stopped taking batches after a kill")
    assert taken()["actor-0"] == before["actor-0"]
    learner.stop.remote("the test is over")
    result = json.loads(_get(ray, run_ref))
    assert "the test is over" in result["error"]
    _, n, _, counts = read_frame(_get(ray, refs[1]))  # the survivor ends at the stop
    assert n == taken()["actor-1"]
    ray.kill(learner)
