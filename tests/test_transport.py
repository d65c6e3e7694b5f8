"""The actor <-> learner transport (minihil.transport): frames, keys, faults, counting once.

Everything runs on 127.0.0.1 with ports the OS picks; every wait is bounded (timeouts of a few
tenths of a second), so a broken transport fails a test instead of hanging it.
"""
import os
import socket
import struct
import threading
import time

import numpy as np
import pytest

import minihil  # noqa: F401  (sets MUJOCO_GL before anything imports mujoco)
from minihil import transport as tp
from minihil.actor import Actor, pack_params, unpack_params
from minihil.hil import NoHuman
from minihil.rlpd import RLPDAgent, RLPDConfig
from minihil.spaces import Box

KEY = b"k" * 32
FAST = dict(heartbeat=0.05, timeout=0.5)


class PointEnv:
    """x in R^2 moves by 0.1 * action towards nothing in particular; 5-step time limit."""

    def __init__(self):
        self.action_space = Box((2,), np.float32, -1.0, 1.0)
        self.observation_space = {"x": Box((2,), np.float32, -np.inf, np.inf)}

    def reset(self, seed=None):
        self.x, self.t = np.random.default_rng(seed).uniform(-1, 1, 2).astype(np.float32), 0
        return {"x": self.x.copy()}, {}

    def step(self, action):
        self.x, self.t = self.x + 0.1 * np.asarray(action, np.float32), self.t + 1
        return {"x": self.x.copy()}, 0.0, False, self.t >= 5, {"success": False}


def real_batches(n, steps=7):
    """``n`` TransitionBatch messages from a real ``Actor`` with a real RLPD policy, and a snapshot."""
    rng = np.random.default_rng(0)
    agent = RLPDAgent(2, 2, RLPDConfig(num_qs=2, num_min_qs=2, hidden_dims=(8,), batch_size=4), rng)
    rngs = {name: np.random.default_rng(i) for i, name in enumerate(("env", "human", "policy"))}
    actor = Actor(PointEnv(), NoHuman(), agent, lambda obs: obs["x"], ["x"], rngs)
    snapshot = pack_params(1, agent.actor_params())
    actor.load_params(snapshot)
    return [actor.collect(steps) for _ in range(n)], snapshot


def same(a: dict, b: dict) -> bool:
    return sorted(a) == sorted(b) and all(a[k].dtype == b[k].dtype and a[k].shape == b[k].shape
                                          and a[k].tobytes() == b[k].tobytes() for k in a)


class Sink:
    """on_batch that records (actor, seq, message), thread-safe."""

    def __init__(self):
        self.got, self.lock = [], threading.Lock()

    def __call__(self, actor, seq, message):
        with self.lock:
            self.got.append((actor, seq, message))

    def seqs(self, actor="a"):
        with self.lock:
            return [s for a, s, _ in self.got if a == actor]


def until(condition, timeout=3.0, step=None):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if step is not None:
            step()
        if condition():
            return True
        time.sleep(0.01)
    return condition()


def quiet(_text):
    pass


def hello(conn, actor="raw"):
    tp.send_frame(conn, "hello", 0, None, actor)
    kind, counted, _, _ = tp.recv_frame(conn, 1.0)
    assert kind == "welcome"
    return counted


def local_port(conn) -> int:
    s = socket.socket(fileno=os.dup(conn.fileno()))
    try:
        return s.getsockname()[1]
    finally:
        s.close()


def hung_up(conn, timeout=2.0) -> bool:
    """True once the server has closed ``conn`` (end of file or reset), False after ``timeout`` s."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        try:
            tp.recv_frame(conn, 0.1)                  # heartbeats may come first
        except (EOFError, ConnectionResetError, BrokenPipeError):
            return True
        except TimeoutError:
            pass
    return False


# ----------------------------------------------------------------------------------------------

def test_loopback_exchange_is_bit_identical_both_ways():
    batches, snapshot = real_batches(3)
    sink = Sink()
    with tp.Server(sink, authkey=KEY, log=quiet, **FAST) as server:
        client = tp.ActorClient(server.address, "a", authkey=KEY, log=quiet, **FAST)
        for b in batches:
            client.send(b)
        server.publish(snapshot)
        assert client.flush(3.0)
        assert until(lambda: client.params is not None, step=lambda: client.poll(0.01))
        client.close()
    assert [s for _, s, _ in sink.got] == [1, 2, 3] and client.acked == [1, 2, 3]
    for sent, (_, _, got) in zip(batches, sink.got):
        assert same(sent, got)
    received = client.take_params()
    assert same(snapshot, received)
    version, params = unpack_params(received)
    assert version == 1 and params and client.take_params() is None
    assert server.counted == 3 and server.duplicates == 0


def test_wrong_or_missing_key_is_refused_and_others_still_served():
    sink = Sink()
    with tp.Server(sink, authkey=KEY, log=quiet, **FAST) as server:
        with pytest.raises(tp.AuthenticationError):
            tp.connect(server.address, b"x" * 32, timeout=1.0)
        bad = tp.ActorClient(server.address, "bad", authkey=b"x" * 32, log=quiet, **FAST)
        bad.send({"action": np.zeros((1, 2), np.float32)})
        assert not bad.connected and bad.outbox           # kept, for a retry
        nokey = tp.connect(server.address, None, timeout=1.0)  # skips the challenge
        tp.send_frame(nokey, "hello", 0, None, "nokey")
        assert until(lambda: sum("authentication failed" in r for _, r in server.refused) >= 3)
        nokey.close()
        good = tp.ActorClient(server.address, "a", authkey=KEY, log=quiet, **FAST)
        good.send(real_batches(1)[0][0])
        assert good.flush(3.0)
        good.close()
    assert sink.seqs() == [1] and sink.seqs("bad") == [] and sink.seqs("nokey") == []


def test_a_keyed_actor_and_a_learner_without_a_key_say_what_is_wrong():
    lines = []
    with tp.Server(Sink(), log=lines.append, **FAST) as server:   # loopback, no key
        client = tp.ActorClient(server.address, "a", authkey=KEY, log=lines.append, **FAST)
        client.send(real_batches(1)[0][0])
        assert not client.connected and client.outbox
        assert any("no HMAC challenge" in line and "without a key" in line for line in lines), lines
        client.close()


def _frame_bytes(kind="batch", seq=1, protocol=tp.PROTOCOL):
    message = real_batches(1, steps=2)[0][0]
    frame = tp.make_frame(kind, seq, message, "raw")
    if protocol != tp.PROTOCOL:
        arrays = tp.decode(frame)
        arrays["frame/protocol"] = np.array(protocol, np.int64)
        frame = tp.encode(arrays)
    return frame


@pytest.mark.parametrize("damage", ["garbage", "truncated npz", "wrong version", "oversized",
                                    "not a batch", "stalls mid-frame", "huge shape", "compressed"])
def test_bad_frames_are_refused_without_a_crash_while_another_client_is_served(damage):
    sink = Sink()
    with tp.Server(sink, authkey=KEY, log=quiet, max_frame_bytes=20_000, **FAST) as server:
        good = tp.ActorClient(server.address, "a", authkey=KEY, log=quiet, **FAST)
        good.send(real_batches(1)[0][0])
        raw = tp.connect(server.address, KEY, timeout=1.0)
        hello(raw)
        frame = _frame_bytes()
        if damage == "garbage":
            raw.send_bytes(b"\x00not an npz at all" * 10)
        elif damage == "truncated npz":
            raw.send_bytes(frame[: len(frame) // 2])
        elif damage == "wrong version":
            raw.send_bytes(_frame_bytes(protocol=tp.PROTOCOL + 1))
        elif damage == "oversized":
            raw.send_bytes(b"\x00" * 20_001)
        elif damage == "not a batch":
            raw.send_bytes(tp.make_frame("batch", 1, {"reward": np.zeros(3, np.float32)}, "raw"))
        elif damage == "stalls mid-frame":  # a length that promises 1000 bytes, then 10 of them
            os.write(raw.fileno(), struct.pack("!i", 1000) + b"0123456789")
        elif damage == "huge shape":  # a header that claims 8 GB, with 8 bytes behind it
            import io
            import zipfile
            npy = io.BytesIO()
            np.lib.format.write_array_header_1_0(npy, {"descr": "<f4", "fortran_order": False,
                                                       "shape": (10**9, 2)})
            buf = io.BytesIO()
            with zipfile.ZipFile(buf, "w") as z:
                z.writestr("action.npy", npy.getvalue() + b"\0" * 8)
            raw.send_bytes(buf.getvalue())
        elif damage == "compressed":
            import io
            buf = io.BytesIO()
            np.savez_compressed(buf, **tp.decode(frame))
            raw.send_bytes(buf.getvalue())
        port = local_port(raw)   # the good client, left silent meanwhile, may be dropped too
        assert until(lambda: [r for p, r in server.refused if p[1] == port], timeout=3.0)
        (reason,) = [r for p, r in server.refused if p[1] == port]
        expected = {"stalls mid-frame": "silent"}.get(damage, "bad frame")
        assert reason.startswith(expected), reason
        if damage == "huge shape":
            assert "claims shape (1000000000, 2)" in reason
        assert hung_up(raw)
        raw.close()
        good.send(real_batches(1)[0][0])             # the other client is still served
        assert good.flush(3.0) and good.acked == [1, 2]
        good.close()
    assert sink.seqs() == [1, 2] and sink.seqs("raw") == []


def test_every_receive_times_out_against_a_silent_peer():
    # a peer that connects and says nothing: the server's handshake read times out
    sink = Sink()
    with tp.Server(sink, authkey=KEY, log=quiet, **FAST) as server:
        mute = socket.create_connection(server.address, timeout=2.0)
        assert until(lambda: any(r.startswith("silent") or "lost" in r for _, r in server.refused))
        mute.close()
    # a peer that authenticates and says hello, then goes quiet (no heartbeats)
    with tp.Server(sink, authkey=KEY, log=quiet, **FAST) as server:
        raw = tp.connect(server.address, KEY, timeout=1.0)
        hello(raw)
        assert until(lambda: any(r.startswith("silent") for _, r in server.refused))
        raw.close()
    # a "learner" that accepts and never speaks: the client's handshake and reads time out
    listener = tp.Listener(("127.0.0.1", 0))
    accepted = []
    t = threading.Thread(target=lambda: accepted.append(listener.accept()), daemon=True)
    t.start()
    client = tp.ActorClient(listener.address, "a", authkey=KEY, log=quiet, heartbeat=0.05, timeout=0.3)
    start = time.monotonic()
    client.send({"action": np.zeros((1, 2), np.float32)})
    assert time.monotonic() - start < 2.0 and not client.connected and len(client.outbox) == 1
    with pytest.raises(TimeoutError):
        tp.recv_frame(tp.connect(listener.address, None, 1.0), 0.1)
    t.join(1.0)
    for c in accepted:
        c.close()
    listener.close()


def test_a_resend_after_a_dropped_ack_is_counted_once():
    batches, _ = real_batches(2)
    sink = Sink()
    with tp.Server(sink, authkey=KEY, log=quiet, **FAST) as server:
        raw = tp.connect(server.address, KEY, timeout=1.0)
        assert hello(raw, "a") == 0
        raw.send_bytes(tp.make_frame("batch", 1, batches[0], "a"))
        assert until(lambda: sink.seqs() == [1])
        raw.close()                                   # the ack is never read: dropped
        raw = tp.connect(server.address, KEY, timeout=1.0)
        assert hello(raw, "a") == 1                   # the welcome says batch 1 was counted
        for seq, b in ((1, batches[0]), (2, batches[1])):
            raw.send_bytes(tp.make_frame("batch", seq, b, "a"))
            while (frame := tp.recv_frame(raw, 1.0))[0] != "ack":
                pass
            assert frame[1] == seq
        raw.send_bytes(tp.make_frame("batch", 4, batches[1], "a"))   # a gap: refused
        assert until(lambda: any("skipped" in r for _, r in server.refused))
        raw.close()
    assert sink.seqs() == [1, 2] and server.counted == 2 and server.duplicates == 1
    assert same(sink.got[1][2], batches[1])


def test_the_outbox_survives_a_server_restart_without_loss_or_duplicates():
    batches, _ = real_batches(8, steps=3)
    sink = Sink()
    server = tp.Server(sink, authkey=KEY, log=quiet, **FAST)
    address = server.address
    client = tp.ActorClient(address, "a", authkey=KEY, log=quiet, backoff=(0.02, 0.1), **FAST)
    for b in batches[:4]:
        client.send(b)
    until(lambda: len(sink.got) >= 2, step=lambda: client.poll(0.0))
    server.close()                                     # acks of some batches may be lost here
    for b in batches[4:]:                              # collected while the learner is down
        client.send(b)
    assert len(client.outbox) >= 4
    acked_before = list(client.acked)
    server = tp.Server(sink, address=address, authkey=KEY, log=quiet, state=server.state_dict(), **FAST)
    try:
        assert client.flush(5.0)
    finally:
        client.close()
        server.close()
    assert sink.seqs() == list(range(1, 9))            # each batch once, in order
    assert sorted(client.acked) == list(range(1, 9)) and len(set(client.acked)) == 8
    assert set(acked_before) <= set(sink.seqs()) and client.connects >= 2
    assert server.duplicates == 0   # the welcome told the client what was counted: nothing resent twice
    for sent, (_, _, got) in zip(batches, sink.got):
        assert same(sent, got)


def test_a_non_loopback_address_without_a_key_is_refused():
    with pytest.raises(ValueError, match="not a loopback address"):
        tp.Server(Sink(), address=("0.0.0.0", 0))
    with pytest.raises(ValueError, match="not a loopback address"):
        tp.ActorClient(("192.0.2.1", 5000), "a")
    with pytest.raises(ValueError, match="not a loopback address"):
        tp.connect(("example.org", 5000))
    assert tp.is_loopback("127.0.0.1") and tp.is_loopback("::1") and tp.is_loopback("localhost")
    with pytest.raises(ValueError, match="address must be"):
        tp.Server(Sink(), address=("127.0.0.1", 70000))


def test_the_key_comes_from_a_private_file_or_the_environment(tmp_path):
    assert tp.load_authkey(None, environ={}) is None
    assert tp.load_authkey(None, environ={tp.AUTHKEY_ENV: "e" * 20}) == b"e" * 20
    path = tmp_path / "key"
    path.write_bytes(b"f" * 20 + b"\n")
    path.chmod(0o600)
    assert tp.load_authkey(path, environ={tp.AUTHKEY_ENV: "e" * 20}) == b"f" * 20  # the file wins
    path.chmod(0o644)
    with pytest.raises(ValueError, match="readable by others"):
        tp.load_authkey(path, environ={})
    path.write_bytes(b"short")
    path.chmod(0o600)
    with pytest.raises(ValueError, match="at least 16"):
        tp.load_authkey(path, environ={})
    with pytest.raises(ValueError, match="cannot read"):
        tp.load_authkey(tmp_path / "missing", environ={})


def test_several_actors_are_served_and_a_batch_the_learner_refuses_drops_only_its_sender():
    batches, snapshot = real_batches(2)

    def on_batch(actor, seq, message):
        if actor == "liar":
            raise ValueError("observation out of range")
        sink(actor, seq, message)

    sink = Sink()
    with tp.Server(on_batch, authkey=KEY, log=quiet, **FAST) as server:
        clients = [tp.ActorClient(server.address, name, authkey=KEY, log=quiet, **FAST)
                   for name in ("a", "b", "liar")]
        server.publish(snapshot)
        for c in clients:
            for b in batches:
                c.send(b)
        assert clients[0].flush(3.0) and clients[1].flush(3.0)
        for c in clients[:2]:
            assert until(lambda: c.params is not None, step=lambda: c.poll(0.01))
            assert same(c.take_params(), snapshot)
        assert until(lambda: any("refused by the learner" in r for _, r in server.refused))
        assert clients[2].outbox and 1 in clients[2].outbox   # never acknowledged, still kept
        for c in clients:
            c.close()
    assert sink.seqs("a") == [1, 2] and sink.seqs("b") == [1, 2] and sink.seqs("liar") == []
    assert server.last_seq == {"a": 2, "b": 2}


def test_the_welcome_tells_a_reconnecting_actor_which_unacked_batches_were_counted():
    """A hand-made learner: counts batch 1, hangs up before its ack, then welcomes the actor back."""
    batch = real_batches(1)[0][0]
    listener = tp.Listener(("127.0.0.1", 0))
    seen = []

    def fake_learner():
        for counted in (0, 1):
            conn = listener.accept()
            tp.set_timeouts(conn, 1.0)
            assert tp.recv_frame(conn, 1.0)[0] == "hello"
            tp.send_frame(conn, "welcome", counted)
            end = time.monotonic() + (1.0 if counted == 0 else 0.3)
            while time.monotonic() < end:
                try:
                    kind, seq, _, _ = tp.recv_frame(conn, 0.05)
                except TimeoutError:
                    continue
                seen.append((counted, kind, seq))
                if kind == "batch":
                    break                        # counted, and the ack is never sent
            conn.close()

    t = threading.Thread(target=fake_learner, daemon=True)
    t.start()
    client = tp.ActorClient(listener.address, "a", log=quiet, backoff=(0.02, 0.05), heartbeat=0.05, timeout=0.5)
    client.send(batch)
    assert until(lambda: client.connects == 2 and not client.outbox, step=lambda: client.poll(0.01))
    t.join(2.0)
    client.close()
    listener.close()
    assert client.acked == [1] and ("batch" in [k for c, k, _ in seen if c == 0])
    assert [k for c, k, _ in seen if c == 1 and k == "batch"] == []   # not resent after the welcome


def test_a_restarted_actor_with_the_same_id_is_numbered_after_its_earlier_life():
    batches, _ = real_batches(2)
    sink = Sink()
    with tp.Server(sink, authkey=KEY, log=quiet, state={"transport/actor": np.array(["a"]),
                                                        "transport/last_seq": np.array([5])},
                   **FAST) as server:
        client = tp.ActorClient(server.address, "a", authkey=KEY, log=quiet, **FAST)
        for b in batches:
            client.send(b)
        assert client.flush(3.0)
        client.close()
    assert sink.seqs() == [6, 7] and client.acked == [6, 7] and server.duplicates == 0
    assert same(sink.got[0][2], batches[0]) and same(sink.got[1][2], batches[1])


def test_a_learner_that_lost_batches_the_actor_forgot_gets_the_next_ones_numbered_after_its_count():
    """A learner restarted from an older checkpoint (it counted 2 of the 4 batches this actor sent
    and forgot): the actor's next batch is numbered 3 for it, not refused as a gap forever."""
    batches, _ = real_batches(5)
    first, second, lines = Sink(), Sink(), []
    with tp.Server(first, authkey=KEY, log=quiet, **FAST) as server:
        address = server.address
        client = tp.ActorClient(address, "a", authkey=KEY, log=lines.append, backoff=(0.02, 0.1), **FAST)
        for b in batches[:4]:
            client.send(b)
        assert client.flush(3.0) and not client.outbox      # acknowledged and saved: forgotten
    with tp.Server(second, address=address, authkey=KEY, log=quiet, state={
            "transport/actor": np.array(["a"]), "transport/last_seq": np.array([2])}, **FAST) as server:
        client.send(batches[4])
        assert client.flush(3.0), lines[-3:]
        assert not [r for _, r in server.refused if "skipped" in r]   # not refused as a gap
        client.close()
    assert second.seqs() == [3] and same(second.got[0][2], batches[4])
    assert any("batches 3..4 are no longer here" in line for line in lines)


def test_after_a_learner_restart_the_kept_batches_count_as_unacknowledged_until_it_takes_them():
    """keep_until_saved: batches acknowledged by a learner that died unsaved are the new learner's
    to acknowledge; until it does, they count in ``unacked`` (the actor's lead), and each number
    is listed in ``acked`` once."""
    batches, _ = real_batches(4)
    first, second = Sink(), Sink()
    with tp.Server(first, authkey=KEY, log=quiet, durable=True, **FAST) as server:
        address = server.address
        client = tp.ActorClient(address, "a", authkey=KEY, log=quiet, backoff=(0.02, 0.1), keep_until_saved=True,
                                **FAST)
        for b in batches:
            client.send(b)
        assert until(lambda: len(client.acked) == 4, step=lambda: client.poll(0.01))
        assert client.unacked == 0 and len(client.outbox) == 4  # acknowledged, kept until saved
    with tp.Server(second, address=address, authkey=KEY, log=quiet, durable=True, manual_ack=True, **FAST) as server:
        assert until(lambda: second.seqs() == [1, 2, 3, 4], step=lambda: client.poll(0.01))
        client.poll(0.05)
        assert client.connects == 2 and client.unacked == 4       # resent, not acknowledged by this learner
        server.ack("a", 4)
        assert until(lambda: client.unacked == 0, step=lambda: client.poll(0.01))
        server.mark_saved({"a": 4})
        assert until(lambda: not client.outbox, step=lambda: client.poll(0.01))
        client.close()
    assert client.acked == [1, 2, 3, 4]


def test_a_second_actor_with_an_id_in_use_waits_and_no_acknowledged_batch_is_dropped():
    """Two processes given the same id: the second is refused while the first is connected (else a
    batch of one would be acknowledged as a resend of the other's and dropped), and gets in after."""
    batches, _ = real_batches(5)
    sink = Sink()
    with tp.Server(sink, authkey=KEY, log=quiet, **FAST) as server:
        one = tp.ActorClient(server.address, "a", authkey=KEY, log=quiet, backoff=(0.02, 0.1), **FAST).start()
        lines = []                                  # (one heartbeats from its thread: never dropped as silent)
        two = tp.ActorClient(server.address, "a", authkey=KEY, log=lines.append, backoff=(0.02, 0.1), **FAST)
        for b in batches[:2]:
            one.send(b)
        assert one.flush(3.0)
        two.send(batches[2])
        assert until(lambda: any("connected already" in r for _, r in server.refused), step=lambda: two.poll(0.01))
        assert not two.connected and two.outbox and sink.seqs() == [1, 2]
        assert any("hung up after our hello" in line for line in lines)
        one.send(batches[3])                        # the first goes on meanwhile: its batch 3
        assert one.flush(3.0)
        one.close()
        two.send(batches[4])
        assert two.flush(3.0)                       # then the second gets in: its batches after it
        two.close()
    assert sink.seqs() == [1, 2, 3, 4, 5] and server.duplicates == 0
    for sent, (_, _, got) in zip([batches[i] for i in (0, 1, 3, 2, 4)], sink.got):
        assert same(sent, got)
