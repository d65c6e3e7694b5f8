"""Actor and learner as processes (minihil.roles, minihil.processes): the same data as one process,
a learner killed with SIGKILL and restarted, an actor killed with SIGKILL, a checkpoint killed
half-way. Tiny state configs; every wait is bounded, so a hang fails a test instead of holding it.
"""
import json
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

import minihil  # noqa: F401  (sets MUJOCO_GL before anything imports mujoco)
from minihil import processes, roles, runfolder, train, transport, wiring
from minihil.buffers import sample_symmetric

KEY = "p" * 32
TINY = ["--task", "insert", "--obs", "state", "--demos", "2", "--batch-size", "16", "--num-qs", "2",
        "--hidden", "16", "--learning-starts", "50", "--checkpoint-every", "100", "--log-every", "100",
        "--eval-trials", "0", "--no-gif"]


def until(condition, timeout, what):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if condition():
            return
        time.sleep(0.05)
    pytest.fail(f"timed out after {timeout} s waiting for {what}")


def test_a_loopback_exchange_fills_the_buffers_as_the_one_process_loop_does():
    """The same actor (same seed, random actions: the order is deterministic) feeds one learner
    directly and another over transport: the buffers and the sampled update inputs are the same."""
    cfg = train.resolve(train.TrainConfig(task="insert", obs="state", steps=60, random_steps=60, send_every=7))
    learners, batches = [], []
    for wire in (False, True):
        run = wiring.build_run(cfg, 0.0)
        learners.append(run.learner)
        got = []
        if wire:
            server = transport.Server(lambda a, s, m: got.append(m), authkey=KEY.encode())
            client = transport.ActorClient(server.address, "a", KEY.encode())
        while run.actor.steps < cfg.steps:
            message = run.actor.collect(min(cfg.send_every, cfg.steps - run.actor.steps))
            if wire:
                client.send(message)
            else:
                got.append(message)
        if wire:
            assert client.flush(5.0)
            client.close()
            server.close()
        for message in got:
            run.learner.ingest(message)
        run.env.close()
        batches.append(sample_symmetric(run.learner.buffers["rl"], run.learner.buffers["rl"], 32,
                                        np.random.default_rng(1)))
    (a, b), (x, y) = [lr.buffers["rl"].transitions() for lr in learners], batches
    assert len(learners[0].buffers["rl"]) == len(learners[1].buffers["rl"]) == 60
    for k in ("action", "reward", "mask", "done"):
        assert a[k].tobytes() == b[k].tobytes() and x[k].tobytes() == y[k].tobytes(), k
    for k in a["obs"]:
        assert a["obs"][k].tobytes() == b["obs"][k].tobytes() and x["next_obs"][k].tobytes() == y["next_obs"][k].tobytes()


def start_learner(run_dir, port, extra=()):
    env = dict(os.environ, MINIHIL_AUTHKEY=KEY)
    return subprocess.Popen([sys.executable, "-m", "minihil.learner", "--listen", f"127.0.0.1:{port}",
                             "--run", str(run_dir), *extra], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


def counters(run_dir):
    try:
        return runfolder.read_json(os.path.join(runfolder.checkpoint_path(run_dir), "state.json"))["counters"]
    except (ValueError, OSError):
        return {}


def test_a_learner_killed_mid_run_resumes_and_no_acknowledged_transition_is_lost_or_counted_twice(tmp_path):
    run_dir, port = tmp_path / "run", processes.free_port()
    learner = start_learner(run_dir, port, TINY + ["--steps", "200", "--send-every", "5", "--actor-lead", "10"])
    client = transport.ActorClient(("127.0.0.1", port), "a", KEY.encode(), keep_until_saved=True,
                                   backoff=(0.05, 0.2), log=lambda text: None).start()  # (the learner starts in ~1 s)
    sent, stop, resumed = [], threading.Event(), threading.Event()

    def act():  # an actor whose every batch is kept here, numbered as the client numbers them (1, 2, ...)
        while client.welcome is None or client.params is None:
            time.sleep(0.02)
        cfg = roles.config_from_welcome(client.welcome, "test")
        actor = roles.make_actor(cfg, roles.actor_rngs(cfg.seed, 0, 0))
        while not client.stopped and not stop.is_set():
            # 30 batches (150 transitions: the checkpoint at 100, not the one at 200), then wait
            # for the restarted learner: no checkpoint can come between the counts read and the kill
            if client.unacked >= 4 or (len(sent) >= 30 and not resumed.is_set()):
                time.sleep(0.002)
                continue
            params = client.take_params()
            if params is not None:
                actor.load_params(params)
            sent.append(actor.collect(cfg.send_every))
            client.send(sent[-1])
        actor.env.close()

    thread = threading.Thread(target=act, daemon=True)
    thread.start()
    try:
        until(lambda: counters(run_dir).get("env_transitions", 0) >= 100, 120, "a first checkpoint")
        # a well-framed batch the learner cannot take in (an observation of another shape): refused,
        # its sender disconnected, and the learner serves on
        bad = dict(sent[0])
        key = next(k for k in bad if k.startswith("obs/"))
        bad[key] = np.zeros((len(bad["action"]), 3, 3), np.float32)
        # (30 s, not the transport's 5: a learner busy with its updates on a loaded 2-core machine
        # was seen to take longer than 5 s to welcome a newcomer, CI of 2026-12-17 01:05 UTC)
        liar = transport.connect(("127.0.0.1", port), KEY.encode(), timeout=30.0)
        transport.send_frame(liar, "hello", 0, None, "liar")
        assert transport.recv_frame(liar, 30.0)[0] == "welcome"
        transport.send_frame(liar, "batch", 1, bad, "liar")
        with pytest.raises((EOFError, ConnectionResetError)):
            for _ in range(200):  # its heartbeats and snapshot, then the hang-up
                transport.recv_frame(liar, 30.0)
        liar.close()
        # kill -9 once the actor's first 30 batches are acknowledged, 20 of them after the checkpoint
        until(lambda: len(sent) >= 30 and client.unacked == 0, 120, "the acks of the first 30 batches")
        assert learner.poll() is None  # (it served on after the bad batch)
        acked_before = set(client.acked)
        at_kill = counters(run_dir)["env_transitions"]
        acked_transitions = sum(len(sent[seq - 1]["action"]) for seq in acked_before)  # (numbered 1, 2, ...)
        assert acked_transitions > at_kill  # some acknowledged batches are not in the checkpoint
        learner.send_signal(signal.SIGKILL)
        learner.wait(10)
        learner = start_learner(run_dir, port)  # the same address; the run folder holds a run: resume
        resumed.set()
        output = learner.communicate(timeout=180)[0]
        assert learner.returncode == 0, output[-3000:]
    finally:
        stop.set()
        if learner.poll() is None:
            learner.kill()
        thread.join(10)
        client.close()
    assert f"resuming {run_dir} at step {at_kill}" in output
    data = np.load(run_dir / "checkpoint" / "rl_buffer.npz", allow_pickle=False)
    actions = data["action"]
    assert len(actions) == 200
    rows = {a.tobytes() for a in actions}
    assert len(rows) == 200  # nothing counted twice (actions are sampled floats: each one is unique)
    acked = set(client.acked)
    kept = [m for seq, m in enumerate(sent, start=1) if seq in acked]
    kept_rows = [a.tobytes() for m in kept for a in m["action"]]
    missing = [r for r in kept_rows if r not in rows]
    # every acknowledged transition is in the final buffer, unless the budget ended before it
    assert len(missing) <= 5 and acked_before <= acked, (len(missing), len(kept_rows))


def test_an_actor_killed_with_sigkill_is_restarted_and_the_learner_goes_on(tmp_path, monkeypatch, capsys):
    children, killed, threads = [], {}, {}
    real_spawn = processes.spawn

    def spawn(args, env):
        children.append((args, real_spawn(args, env)))
        threads[args[0]] = env["OPENBLAS_NUM_THREADS"]
        return children[-1][1]

    monkeypatch.setattr(processes, "spawn", spawn)
    key = "s" * 64  # the children's key, known here to look for it where it must not be
    monkeypatch.setattr(processes.secrets, "token_hex", lambda n: key)

    def killer():
        until(lambda: counters(tmp_path / "run").get("env_transitions", 0) >= 50, 120, "a first checkpoint")
        for args, p in children:
            if "actor-1" in args:
                p.send_signal(signal.SIGKILL)
                killed["pid"] = p.pid
                return

    thread = threading.Thread(target=killer, daemon=True)
    thread.start()
    code = train.main(TINY + ["--steps", "200", "--checkpoint-every", "50", "--processes", "--actors", "2",
                              "--learner-threads", "2", "--out", str(tmp_path / "run")])
    thread.join(5)
    out = capsys.readouterr().out
    assert code == 0 and killed, out[-2000:]
    assert "actor-1 ended with signal SIGKILL; restarting it" in out
    assert sum("actor-1" in args for args, _ in children) == 2
    assert all(p.poll() is not None for _, p in children)  # no child left running
    final = counters(tmp_path / "run")
    assert final["env_transitions"] == 200
    # --utd caps the learner (0.5 after --learning-starts 50): it takes a batch in only once the
    # updates owed for the earlier ones are made, so it ends at most one batch (10) short of the cap
    cap = roles.allowed_updates(0.5, 200, 50)
    assert cap - 0.5 * 10 <= final["updates"] <= cap, (final["updates"], cap)
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    assert config["train"]["processes"] is True and config["train"]["actors"] == 2
    assert threads == {"minihil.learner": "2", "minihil.actor": "1"}  # --learner-threads: the learner's only
    # the key went to the children in their environment only: not on a command line, not in a file
    assert not [args for args, _ in children if any(key in a for a in args)]
    for folder, _, files in os.walk(tmp_path / "run"):
        for name in files:
            with open(os.path.join(folder, name), "rb") as f:
                assert key.encode() not in f.read(), name


def test_a_learner_that_cannot_listen_or_reach_is_a_clear_error(tmp_path, capsys):
    with transport.Server(lambda *a: None) as server:  # the port is taken
        host, port = server.address
        code = roles.learner_main(["--listen", f"{host}:{port}", "--run", str(tmp_path / "r")] + TINY)
    assert code == 1 and "cannot listen there" in capsys.readouterr().err
    assert roles.learner_main(["--listen", "10.1.2.3:5000", "--run", str(tmp_path / "r")] + TINY) == 1
    assert "not a loopback address and no key" in capsys.readouterr().err
    assert roles.actor_main(["--learner", "nowhere"]) == 1
    assert "expected HOST:PORT" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


CHECKPOINT_LOOP = """
import sys, minihil
from minihil import train, loop
cfg = train.resolve(train.TrainConfig(task="insert", obs="state", steps=50, demos=1, hidden=16, num_qs=2, human="none",
                                      out=sys.argv[1]))
run = train.build_run(cfg, 0.0)
import os; os.makedirs(run.dir)
loop.start(run, None)  # demos, checkpoint 0
print("ready", flush=True)
while True:
    run.learner.ingest(run.actor.collect(5))  # (the buffers grow between checkpoints: each one differs)
    loop.checkpoint(run)
"""


def test_a_kill_during_checkpoint_writes_leaves_a_checkpoint_that_loads(tmp_path):
    """SIGKILL at several moments while checkpoints are being written, one after another: each time
    the folder holds a whole checkpoint that ``check_checkpoint`` reads and checks."""
    for i, delay in enumerate((0.07, 0.29)):
        out = tmp_path / f"run{i}"
        p = subprocess.Popen([sys.executable, "-c", CHECKPOINT_LOOP, str(out)], stdout=subprocess.PIPE, text=True)
        try:
            lines = [p.stdout.readline().strip() for _ in range(2)]  # the demos line, then ready
            assert lines[-1] == "ready", lines
            time.sleep(delay)
        finally:
            p.kill()
            p.wait(10)
        point = runfolder.check_checkpoint(str(out), wiring.STREAMS)
        assert point["state"]["counters"]["demo_transitions"] > 0
