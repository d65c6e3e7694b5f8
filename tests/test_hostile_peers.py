"""A hostile peer (review of 2026-12-16, /tmp/review2): what an actor may not make the learner
believe or do, what a peer that is not yet known may send, and the clear errors for odd
addresses and keys. Every wait is bounded; nothing here depends on how fast the machine is.
"""
import dataclasses
import json
import os
import socket
import stat
import struct
import subprocess
import sys
import threading

import numpy as np
import pytest

import minihil  # noqa: F401  (sets MUJOCO_GL before anything imports mujoco)
from minihil import frames, processes, roles, train, transport as tp
from minihil.loop import TrainingStopped
from test_transport import quiet, until as _until  # noqa: E402  (the transport tests' waiting helpers)


def until(condition, step=None):
    return _until(condition, timeout=5.0, step=step)  # these tests' peers start processes: a longer wait

KEY = b"h" * 32
FAST = dict(heartbeat=0.05, timeout=0.5)




# ---------------------------------------------------------------------------------------------
# Learner.check: what a batch may claim (findings 2, 3, 4b)

@pytest.fixture(scope="module")
def pick_run():
    """A learner and its actor for pick_insert (one gripper), and one batch that ends an episode."""
    cfg = train.resolve(train.TrainConfig(task="pick_insert", obs="state", steps=400, demos=0, hidden=16,
                                          num_qs=2, batch_size=8, random_steps=400))
    run = roles.build_learner_run(cfg, 0.0)
    actor = roles.make_actor(cfg, roles.actor_rngs(cfg.seed, 0, 0))
    actor.load_params(run.learner.snapshot())
    batches = [actor.collect(run.env.max_steps // 4) for _ in range(5)]  # the 4th (or 5th) ends the episode
    actor.env.close()
    ended = next(b for b in batches if b["done"].any())
    middle = next(b for b in batches if not b["done"].any())
    yield run.learner, ended, middle, run.env.max_steps
    run.env.close()


def with_(message, **entries):
    return {**message, **{k.replace("__", "/"): v for k, v in entries.items()}}


def test_a_real_batch_passes_the_check(pick_run):
    learner, ended, middle, _ = pick_run
    learner.check(ended)
    learner.check(middle)
    assert len(ended["episode/length"]) == 1 and len(middle["episode/length"]) == 0


def test_a_grasp_action_out_of_range_or_not_the_actions_gripper_entry_is_refused(pick_run):
    learner, ended, _, _ = pick_run
    g = ended["grasp_action"]
    for bad, why in [(np.full_like(g, 7), "grasp_action.*0..2"),               # lv_grasp7 (killed the learner)
                     (np.full(g.shape, 2**64 - 1, np.uint64), "grasp_action"),  # stored as -1 by add_batch
                     ((g + 1) % 3, "gripper entries"),                        # lv_grasp_mismatch (wrong labels)
                     (g.astype(np.float64), "integer")]:
        with pytest.raises(ValueError, match=why):
            learner.check(with_(ended, grasp_action=bad))


def test_invented_episode_statistics_are_refused(pick_run):
    learner, ended, middle, max_steps = pick_run
    one = lambda v, dtype=np.int64: np.array([v], dtype)  # noqa: E731
    T = len(ended["action"])
    for message, why in [
            (with_(ended, episode__length=one(10**12)), "episode/length"),        # lv_episodes
            (with_(ended, episode__length=one(max_steps + 1)), "episode/length"),
            (with_(ended, episode__length=one(T - 1)), "episode/length"),         # shorter than the batch
            (with_(ended, episode__intervened_steps=one(-5)), "intervened_steps"),
            (with_(ended, episode__intervened_steps=one(int(ended["episode/length"][0]) + 1)), "intervened_steps"),
            (with_(ended, episode__success=one(2)), "success"),
            # episodes that the batch does not end: 15 "successful" episodes of a 150-transition run
            (with_(middle, episode__success=one(1, bool), episode__length=one(T),
                   episode__intervened_steps=one(0)), "done row"),
            (with_(ended, episode__success=ended["episode/success"][:0], episode__length=ended["episode/length"][:0],
                   episode__intervened_steps=ended["episode/intervened_steps"][:0]), "done row")]:
        with pytest.raises(ValueError, match=why):
            learner.check(message)


def test_values_no_env_gives_are_refused(pick_run):
    learner, ended, _, _ = pick_run
    action = ended["action"].copy()
    action[:, :] = 50.0                                     # lv_action5
    with pytest.raises(ValueError, match=r"\[-1, 1\]"):
        learner.check(with_(ended, action=action))
    with pytest.raises(ValueError, match="reward"):         # lv_reward: the critic's loss inf later
        learner.check(with_(ended, reward=np.full_like(ended["reward"], 1e30)))
    with pytest.raises(ValueError, match="mask"):
        learner.check(with_(ended, mask=np.full_like(ended["mask"], 0.5)))



# ---------------------------------------------------------------------------------------------
# A refused batch: the actor is told why and stops; --processes ends the run (finding 8)

def test_a_refused_batch_is_told_to_its_actor_who_stops_instead_of_resending_it():
    def on_batch(actor, seq, message):
        raise ValueError("ReplayBuffer.add: mask must be 0 or 1, got 0.5")

    logged = []
    with tp.Server(on_batch, authkey=KEY, log=quiet, **FAST) as server:
        client = tp.ActorClient(server.address, "a", KEY, log=logged.append, backoff=(0.01, 0.01), **FAST)
        client.send({"action": np.zeros((2, 1), np.float32), "reward": np.zeros(2, np.float32),
                     "mask": np.full(2, 0.5, np.float32), "done": np.zeros(2, bool), "intervened": np.zeros(2, bool)})
        assert until(lambda: client.batch_refused, step=lambda: client.poll(0.01))
        assert "refused batch 1" in client.refused and "mask must be 0 or 1, got 0.5" in client.refused
        for _ in range(5):  # each poll would reconnect (backoff 0.01 s) and send the batch again
            client.poll(0.05)
        assert client.connects == 1 and not client.connected
        assert server.counted == 0 and len(server.refused) == 1
        client.close()
    assert not [line for line in logged if "reconnecting" in line]


def test_the_actor_process_exits_with_the_learners_reason():
    """lv_mask: the actor resent the refused batch forever (750 refusals in 55 s); now it exits."""
    cfg = train.resolve(train.TrainConfig(task="insert", obs="state", steps=100, demos=0, hidden=16, num_qs=2,
                                          batch_size=8))
    run = roles.build_learner_run(cfg, 0.0)
    snapshot = run.learner.snapshot()
    run.env.close()

    def on_batch(actor, seq, message):
        raise ValueError("episode/length 1000000000000 outside 1..100")

    welcome = {"config": np.array(json.dumps(dataclasses.asdict(cfg)))}
    with tp.Server(on_batch, authkey=KEY, log=quiet, welcome=welcome, heartbeat=0.2, timeout=5.0) as server:
        server.publish(snapshot)
        actor = subprocess.Popen([sys.executable, "-m", "minihil.actor", "--learner",
                                  f"{server.address[0]}:{server.address[1]}", "--id", "x"],
                                 env=dict(os.environ, **{tp.AUTHKEY_ENV: KEY.decode()}),
                                 stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        try:
            out = actor.communicate(timeout=60)[0]
        finally:
            if actor.poll() is None:  # (before the fix: it resends the batch for ever)
                actor.kill()
                actor.wait()
        assert until(lambda: server.refused)  # (logged once its thread has sent the refused frame)
        refusals = len(server.refused)        # (the actor is gone: no more can come)
    assert actor.returncode == tp.REFUSED_EXIT, out[-2000:]
    assert "refused batch 1" in out and "episode/length 1000000000000 outside 1..100" in out
    assert refusals == 1   # sent once, not again and again


LIAR = """
import sys
import numpy as np
from minihil import actor, roles
real = actor.Actor.collect
def collect(self, n):  # lv_mask: every batch with mask 0.5
    message = real(self, n)
    return {**message, "mask": np.full_like(message["mask"], 0.5)}
actor.Actor.collect = collect
sys.exit(roles.actor_main(sys.argv[1:]))
"""

SUPERVISOR = """
import subprocess, sys
from minihil import processes, train
real_spawn = processes.spawn
def spawn(args, env):  # the actors lie (LIAR); the learner is the real one
    print("spawned", args[0], flush=True)
    if args[0] == "minihil.actor":
        return subprocess.Popen([sys.executable, "-c", sys.argv[1], *args[1:]], env=env,
                                preexec_fn=processes._die_with_parent)  # (no orphan if this one is killed)
    return real_spawn(args, env)
processes.spawn = spawn
sys.exit(train.main(sys.argv[2:]))
"""


def supervised_run(actor_script, tmp_path):
    """A tiny insert run with --processes whose actors run ``actor_script`` (SUPERVISOR); returns
    its exit code and output."""
    p = subprocess.Popen([sys.executable, "-c", SUPERVISOR, actor_script, "--task", "insert", "--obs", "state",
                          "--demos", "1", "--batch-size", "8", "--num-qs", "2", "--hidden", "16", "--steps", "100",
                          "--eval-trials", "0", "--no-gif", "--processes", "--out", str(tmp_path / "run")],
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        out = p.communicate(timeout=90)[0]
    finally:
        if p.poll() is None:  # (its children get SIGTERM when it dies: PR_SET_PDEATHSIG)
            p.kill()
            p.wait()
    return p.returncode, out


def test_processes_ends_the_run_when_the_learner_refuses_an_actor(tmp_path):
    """A real learner and supervisor, an actor that lies: the learner refuses its first batch, the
    actor exits with REFUSED_EXIT saying why, and the supervisor ends the run instead of
    restarting it (a new one would send the same). Before: the actor resent it for ever."""
    code, out = supervised_run(LIAR, tmp_path)
    assert code == 1, out[-3000:]
    assert "refused batch 1: ReplayBuffer.add: mask must be 0 or 1, got 0.5" in out, out[-3000:]
    assert "actor-0 ended with exit code 3: the learner refused it" in out, out[-3000:]
    assert out.count("spawned minihil.actor") == 1, out[-3000:]   # not restarted


GONE = """
import sys
from minihil import actor, roles
from minihil.viewer import ViewerGone
def collect(self, n):  # the person's viewer went away (as KeyboardHuman raises it)
    raise ViewerGone("the viewer window was closed; a run with a person at the viewer stops here")
actor.Actor.collect = collect
sys.exit(roles.actor_main(sys.argv[1:]))
"""


def test_processes_ends_the_run_when_an_actors_viewer_is_gone(tmp_path):
    """A person's viewer closed in an actor process: the actor says so and exits with
    VIEWER_GONE_EXIT, and the supervisor ends the run (a restart would open a new window for
    nobody). Before: a traceback, and the supervisor restarted it."""
    code, out = supervised_run(GONE, tmp_path)
    assert code == 1, out[-3000:]
    assert "minihil.actor: the viewer window was closed" in out and "Traceback" not in out, out[-3000:]
    assert "actor-0's viewer was closed" in out and "--resume" in out, out[-3000:]
    assert out.count("spawned minihil.actor") == 1, out[-3000:]   # not restarted


# ---------------------------------------------------------------------------------------------
# Addresses (finding 10)

@pytest.mark.parametrize("address, why", [("[::1]:5555", "IPv6"), ("::1:5555", "IPv6"),
                                          ("localhost:5555:1", "one colon")])
def test_odd_listen_addresses_are_refused_before_the_demos_naming_the_flag(tmp_path, capsys, address, why):
    run_dir = tmp_path / "r"
    code = roles.learner_main(["--listen", address, "--run", str(run_dir), "--task", "insert", "--obs", "state",
                               "--demos", "1"])
    err = capsys.readouterr().err
    assert code == 1 and "--listen" in err and why in err, err
    assert not run_dir.exists()                     # before the demos: no config.json, no checkpoint/
    assert roles.actor_main(["--learner", address]) == 1
    err = capsys.readouterr().err
    assert "--learner" in err and why in err, err


def test_a_port_must_be_ascii_digits():
    assert roles.parse_address("127.0.0.1:5555", "--listen") == ("127.0.0.1", 5555)
    for text in ("127.0.0.1:５５５５", "127.0.0.1: 5555", "127.0.0.1:"):
        with pytest.raises(ValueError, match="--listen .*expected HOST:PORT"):
            roles.parse_address(text, "--listen")


def test_an_ipv6_address_is_refused_by_the_transport_itself():
    with pytest.raises(ValueError, match="IPv6"):
        tp.Server(quiet, ("::1", 0))
    with pytest.raises(ValueError, match="IPv6"):
        tp.ActorClient(("::1", 5555), "a")


# ---------------------------------------------------------------------------------------------
# Peers not yet known (findings 11, 12)

def raw_connection(address):
    return socket.create_connection(address, timeout=5.0)


def test_a_peer_that_has_not_said_hello_may_send_only_a_small_frame():
    """garbage.py big: each connection could announce 256 MiB and the learner read it all."""
    logged = []
    with tp.Server(quiet, log=logged.append, **FAST) as server:
        s = raw_connection(server.address)
        s.sendall(struct.pack("!i", 200 * 2**20) + b"\0" * 4096)  # a 200 MB frame announced, 4 KB sent
        assert until(lambda: server.refused)
        (_, reason), = server.refused
        assert "frame longer than the 4096 bytes" in reason, reason  # (not read to its end: 200 MB)
        s.close()


def test_connections_that_have_not_said_hello_are_capped():
    with tp.Server(quiet, log=quiet, heartbeat=0.5, timeout=10.0) as server:
        silent = [raw_connection(server.address) for _ in range(tp.MAX_GREETING)]
        assert until(lambda: server._greeting == tp.MAX_GREETING)
        extra = [raw_connection(server.address) for _ in range(3)]
        for s in extra:  # hung up on at once (not after the 10 s timeout)
            s.settimeout(5.0)
            assert s.recv(10) == b""
        assert server.turned_away == 3
        for s in silent + extra:
            s.close()
        assert until(lambda: server._greeting == 0)
        client = tp.ActorClient(server.address, "a", log=quiet, **FAST)  # a real actor gets in again
        assert until(lambda: client.connected, step=lambda: client.poll(0.01))
        client.close()


def test_a_long_actor_id_or_frame_type_makes_a_short_log_line():
    lines = []
    with tp.Server(quiet, log=lines.append, **FAST) as server:
        conn = tp.connect(server.address)
        conn.send_bytes(frames.encode({"frame/type": np.array("hello"), "frame/protocol": np.array(frames.PROTOCOL),
                                       "frame/seq": np.array(0), "frame/actor": np.array("A" * 500 + "\n\x1b[31m")}))
        assert until(lambda: lines)
        conn.close()
    assert len(lines[0]) < 300 and "(506 characters)" in lines[0] and "\x1b" not in lines[0], lines[0]
    with pytest.raises(frames.FrameError) as e:
        frames.read_frame(frames.encode({"frame/type": np.array("x" * 10**5), "frame/protocol": np.array(frames.PROTOCOL),
                                         "frame/seq": np.array(0), "frame/actor": np.array("")}))
    assert len(str(e.value)) < 300
    with pytest.raises(ValueError) as e:
        tp.ActorClient(("127.0.0.1", 5555), "B" * 10**6)
    assert len(str(e.value)) < 300
    with pytest.raises(ValueError) as e:  # a learner's welcome with a 10,000-character setting name
        roles.config_from_welcome({"config": np.array(json.dumps({"C" * 10**4: 1}))}, "127.0.0.1:5555")
    assert len(str(e.value)) < 500


# ---------------------------------------------------------------------------------------------
# Keys (finding 19)

def test_a_key_variable_that_is_not_utf8_is_named():
    environ = {tp.AUTHKEY_ENV: os.fsdecode(b"\xff\xfe" * 16)}  # as os.environ holds undecodable bytes
    with pytest.raises(ValueError, match=r"\$MINIHIL_AUTHKEY is not UTF-8"):
        tp.load_authkey(environ=environ)


def test_a_key_file_must_be_a_regular_file_and_a_fifo_does_not_hang(tmp_path):
    fifo = tmp_path / "key.fifo"
    os.mkfifo(fifo, 0o600)
    result = []

    def load():
        try:
            tp.load_authkey(fifo)
        except ValueError as e:
            result.append(str(e))
    thread = threading.Thread(target=load, daemon=True)
    thread.start()
    thread.join(5.0)
    if thread.is_alive():  # (before the fix: open() waits for a writer; give it one, then fail)
        with open(os.open(fifo, os.O_WRONLY | os.O_NONBLOCK), "wb"):
            pass
        pytest.fail("load_authkey hung on a FIFO")
    assert result and "--authkey-file" in result[0] and "not a regular file" in result[0]
    folder = tmp_path / "keys"
    folder.mkdir(mode=0o700)
    with pytest.raises(ValueError, match="not a regular file"):
        tp.load_authkey(folder)
    big = tmp_path / "big.key"
    big.write_bytes(b"k" * (tp.MAX_AUTHKEY_FILE_BYTES + 1))
    big.chmod(stat.S_IRUSR | stat.S_IWUSR)
    with pytest.raises(ValueError, match="longer than"):
        tp.load_authkey(big)


def test_processes_with_a_person_and_no_x_server_says_so_before_spawning(tmp_path, monkeypatch, capsys):
    """A hostile review: DISPLAY naming no X server with --human keyboard --processes made each
    actor fail on its viewer and be restarted three times (four messages, then "every actor
    process has died"). Now the command says it once, before any child is started."""
    from minihil import processes
    monkeypatch.setenv("DISPLAY", ":77")
    monkeypatch.setattr(processes.os.path, "exists",
                        lambda p, real=os.path.exists: False if p == "/tmp/.X11-unix/X77" else real(p))
    monkeypatch.setattr(processes, "spawn", lambda *a, **k: pytest.fail("a child was spawned"))
    code = train.main(["--task", "insert", "--obs", "state", "--human", "keyboard", "--processes", "--demos", "1",
                       "--steps", "40", "--hidden", "16", "--batch-size", "8", "--eval-trials", "0", "--no-gif",
                       "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err
    assert code == 1 and "no X server runs on DISPLAY=:77" in err, err
