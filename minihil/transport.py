"""Actor and learner in separate processes (HIL-SERL Section 3.2, Fig. 2): the learner's end of the wire.

The actor sends TransitionBatch messages to the learner and the learner sends ParamSnapshot
messages back (both described in ``minihil.actor``), over the standard library's
``multiprocessing.connection``, with nothing ever unpickled. Four files, one idea each, read in
this order (each imports only the ones before it):

* ``minihil.frames``: the bytes of a frame (a versioned npz with a type and a sequence number),
  made and checked;
* ``minihil.channel``: keys and addresses, and connections where every read has a time limit
  (the HMAC challenge, ``recv_bytes`` with a maximum length, socket timeouts);
* ``minihil.actor_client``: the actor's end (``ActorClient``: the outbox, acks, reconnects with
  backoff);
* this module: the learner's end (``Server``), and the names of the three others, so that
  ``transport.make_frame``, ``transport.connect`` or ``transport.ActorClient`` work as before.

Counting once: the learner counts batch ``seq`` of an actor only when it is the next one
(last counted + 1); an older one (a resend after a lost ack) is acknowledged again but not
counted; a newer one (a gap) is a protocol error. ``Server.state_dict`` holds the last counted
sequence number of each actor, to be saved with the learner's checkpoint, so that a restarted
learner still counts every batch once. Losing nothing: an actor that keeps each batch until it is
``saved`` (``ActorClient(keep_until_saved=True)``) resends, after a learner restarted from its
checkpoint, every batch that the checkpoint does not hold, however many were acknowledged.
"""
import collections
import socket
import threading
import time
from multiprocessing.connection import (AuthenticationError, Connection, Listener,  # noqa: F401
                                        answer_challenge, deliver_challenge)

import numpy as np

from minihil.actor import decode, encode  # noqa: F401  (transport.encode/decode, as before the split)
from minihil.actor_client import REFUSED_EXIT, ActorClient, RefusedByLearner  # noqa: F401
from minihil.channel import (AUTHKEY_ENV, DEFAULT_HOST, MAX_AUTHKEY_FILE_BYTES, MIN_AUTHKEY_BYTES, _log,  # noqa: F401
                             check_address,
                             connect, is_loopback, load_authkey, recv_frame, send_frame, set_timeouts)
from minihil.frames import (BATCH_KEYS, MAX_ACTOR_ID, MAX_FRAME_BYTES, MAX_HELLO_BYTES, MAX_REASON,  # noqa: F401
                            PROTOCOL, TYPES, FrameError, make_frame, read_frame, short)

BACKLOG = 16                        # connections waiting to be accepted
MAX_GREETING = 8                    # connections at once that have not yet said hello (the rest: hung up on)
KEEP_REFUSED = 1000                 # the latest refusals kept in ``Server.refused``


class BatchRefused(FrameError):
    """A well-formed batch that ``on_batch`` refused (its sender is told why: a ``refused`` frame
    with ``reason``, on_batch's words)."""

    def __init__(self, seq: int, reason: str):
        super().__init__(f"batch {seq} refused by the learner: {reason}")
        self.reason = reason


class Server:
    """Serves any number of actors: takes their batches, acknowledges them, sends snapshots.

    One thread per connection (plus one that accepts). Threads, not one ``select`` loop, because
    the handshake and a frame's body are blocking reads: with a thread each, a slow or hostile
    peer holds up only its own thread for at most ``timeout`` seconds, and the code reads top to
    bottom. Batches reach ``on_batch`` one at a time (a lock), so the learner needs no locking.
    Before a peer has said hello (the key's challenge, then its hello frame) it may send at most
    ``MAX_HELLO_BYTES`` (not the ``max_frame_bytes`` of a batch), and at most ``MAX_GREETING``
    such peers are served at once: a connection beyond them is closed at once (and logged).

    Args:
        on_batch: ``(actor_id, seq, message) -> None``, called once per counted batch; a
            ValueError from it refuses the frame (logged, no ack, a ``refused`` frame with the
            reason to the peer, which is then disconnected).
        address: ``(host, port)``; port 0 picks a free port (see ``self.address``).
        authkey: bytes or None (only on a loopback host); see ``load_authkey``.
        heartbeat: seconds of quiet after which a heartbeat frame is sent.
        timeout: seconds of silence after which a peer is dropped; also the read timeout inside
            a frame and for the handshake.
        state: a ``state_dict()`` of an earlier server (from the learner's checkpoint).
        welcome: a dict of arrays every actor gets in its welcome frame (e.g. the run's settings).
        durable: batches are ``saved`` only when the learner says so (``mark_saved``, after a
            checkpoint); otherwise at once, when they are counted.
        manual_ack: batches are acknowledged only when the learner says so (``ack``, once it
            has taken them in), not when they are counted: an actor that waits for its acks
            then keeps pace with the learner.
        log: ``(text) -> None`` for refusals and disconnects (default: stderr).
    """

    def __init__(self, on_batch, address=(DEFAULT_HOST, 0), authkey=None, heartbeat=0.5, timeout=5.0,
                 max_frame_bytes=MAX_FRAME_BYTES, state=None, log=_log, welcome=None, durable=False,
                 manual_ack=False):
        self.authkey = authkey
        check_address(address, authkey)
        if not 0 < heartbeat < timeout:
            raise ValueError(f"need 0 < heartbeat < timeout, got heartbeat={heartbeat}, timeout={timeout}")
        self.on_batch, self.heartbeat, self.timeout = on_batch, heartbeat, timeout
        self.max_frame_bytes, self.log = max_frame_bytes, log
        self.welcome, self.durable, self.manual_ack = dict(welcome or {}), durable, manual_ack
        self.acks = {}            # manual_ack: actor id -> last batch the learner took in
        self.last_seq = {}        # actor id -> last counted batch sequence number
        self.saved = {}           # actor id -> last batch in the learner's checkpoint (durable)
        self.counted = 0          # batches handed to on_batch
        self.duplicates = 0       # resent batches acknowledged but not counted
        self.refused = collections.deque(maxlen=KEEP_REFUSED)  # (peer, reason) of the latest dropped connections
        self.turned_away = 0      # connections closed at once: MAX_GREETING others were saying hello
        self._greeting = 0        # connections in the handshake now (not yet past their hello)
        self.connected = {}       # actor id -> 1 while it is connected (one connection per id)
        self._params = (0, None)  # (snapshot number, frame bytes) of the newest snapshot
        self._lock = threading.Lock()
        self._closing = threading.Event()
        self._stopping = threading.Event()  # the run is over: every actor gets a stop frame
        self._threads = []
        if state is not None:
            self.load_state_dict(state)
        self._listener = Listener(address, backlog=BACKLOG)  # no authkey: each peer's thread runs the handshake
        self.address = self._listener.address
        self._accepter = threading.Thread(target=self._accept_loop, daemon=True, name="transport-accept")
        self._accepter.start()

    def state_dict(self) -> dict:
        with self._lock:
            ids = sorted(self.last_seq)
            return {"transport/actor": np.array(ids, dtype=str).reshape(len(ids)),
                    "transport/last_seq": np.array([self.last_seq[i] for i in ids], np.int64)}

    def load_state_dict(self, state: dict) -> None:
        ids, seqs = state["transport/actor"], state["transport/last_seq"]
        if ids.shape != seqs.shape or ids.ndim != 1:
            raise ValueError(f"transport state: {ids.shape} actor ids for {seqs.shape} sequence numbers")
        with self._lock:
            self.last_seq = {str(i): int(s) for i, s in zip(ids, seqs)}
            self.saved = dict(self.last_seq)  # what a checkpoint holds is saved

    def mark_saved(self, seqs: dict) -> None:
        """The learner's checkpoint now holds every batch up to ``seqs[actor]`` of each actor:
        tell them (``saved`` frames), so that they may forget those batches."""
        with self._lock:
            for actor, seq in seqs.items():
                self.saved[actor] = max(self.saved.get(actor, 0), int(seq))

    def ack(self, actor: str, seq: int) -> None:
        """manual_ack: the learner has taken in every batch up to ``seq`` of ``actor``."""
        with self._lock:
            self.acks[actor] = max(self.acks.get(actor, 0), int(seq))

    def stop(self) -> None:
        """Tell every actor, connected now or later, that the run is over (a ``stop`` frame)."""
        self._stopping.set()

    def publish(self, snapshot: dict) -> None:
        """Send ``snapshot`` (a ParamSnapshot) to every connected actor, and to later ones."""
        with self._lock:
            number = self._params[0] + 1
            # one tuple, replaced whole: the connection threads read it without the lock
            self._params = (number, make_frame("params", number, snapshot))

    def _accept_loop(self):
        while not self._closing.is_set():
            try:
                conn = self._listener.accept()
            except OSError:
                break
            if self._closing.is_set():
                conn.close()
                break
            peer = self._listener.last_accepted
            with self._lock:
                full = self._greeting >= MAX_GREETING
                self._greeting += not full
                self.turned_away += full
                n = self.turned_away
            if full:  # (logged the 1st, 2nd, 4th, 8th, ... time: a flood makes a few lines)
                conn.close()
                if n & (n - 1) == 0:
                    self.log(f"peer {peer[0]}:{peer[1]}: {MAX_GREETING} connections are saying hello already; "
                             f"hung up ({n} so far)")
                continue
            t = threading.Thread(target=self._serve, args=(conn, peer), daemon=True, name=f"transport-{peer}")
            self._threads = [x for x in self._threads if x.is_alive()] + [t]
            t.start()

    def _refuse(self, peer, reason: str) -> None:
        reason = reason if len(reason) <= MAX_REASON else reason[:MAX_REASON] + " ..."
        with self._lock:
            self.refused.append((peer, reason))
        self.log(f"peer {peer[0]}:{peer[1]}: {reason}; disconnected")

    def _greeted(self, greeting: list) -> None:
        """The connection has said hello (or is gone): it no longer counts towards MAX_GREETING."""
        if greeting:
            greeting.clear()
            with self._lock:
                self._greeting -= 1

    def _serve(self, conn, peer):
        greeting = [1]
        try:
            set_timeouts(conn, self.timeout)
            if self.authkey is not None:
                try:
                    deliver_challenge(conn, self.authkey)   # the order of Listener.accept
                    answer_challenge(conn, self.authkey)
                except BlockingIOError:                     # SO_RCVTIMEO: nothing said in time
                    raise TimeoutError(f"no answer to the challenge within {self.timeout} s") from None
                except (OSError, EOFError) as e:            # e.g. a frame where a digest belongs
                    raise AuthenticationError(f"{type(e).__name__}: {e}") from None
            kind, _, actor, _ = recv_frame(conn, self.timeout, min(MAX_HELLO_BYTES, self.max_frame_bytes))
            if kind != "hello" or not actor or len(actor) > MAX_ACTOR_ID:  # (read_frame: printable)
                raise FrameError(f"first frame must be a hello with an actor id of 1..{MAX_ACTOR_ID} characters, "
                                 f"got {kind!r} {short(actor)}")
            self._greeted(greeting)
            with self._lock:
                if actor in self.connected:
                    # Two processes with one id would share its numbering: a batch of one would
                    # be taken for a resend of the other's, acknowledged and dropped.
                    raise FrameError(f"actor id {actor!r} is connected already (give each actor its own "
                                     f"--id; a restarted one gets in once the old connection ends)")
                counted, saved = self.last_seq.get(actor, 0), self.saved.get(actor, 0)
                self.connected[actor] = 1
            try:
                send_frame(conn, "welcome", counted, {**self.welcome, "saved": np.array(saved, np.int64)})
                self._exchange(conn, actor, saved)
            finally:
                with self._lock:
                    del self.connected[actor]
            self.log(f"peer {peer[0]}:{peer[1]} ({actor}): server closing")
        except AuthenticationError as e:
            self._refuse(peer, f"authentication failed ({e})")
        except FrameError as e:
            self._refuse(peer, f"bad frame: {e}")
        except TimeoutError as e:
            self._refuse(peer, f"silent: {e}")
        except (EOFError, OSError) as e:
            if self._stopping.is_set() and isinstance(e, EOFError):  # a goodbye after the stop frame
                self.log(f"peer {peer[0]}:{peer[1]}: left after the stop")
            else:
                self._refuse(peer, f"connection lost ({type(e).__name__}: {e})")
        finally:
            self._greeted(greeting)
            conn.close()

    def _exchange(self, conn, actor, sent_saved):
        sent_params, last_sent, last_heard = 0, time.monotonic(), time.monotonic()
        stop_sent, sent_ack = False, sent_saved
        while not self._closing.is_set():
            number, frame = self._params
            if number > sent_params:
                conn.send_bytes(frame)
                sent_params, last_sent = number, time.monotonic()
            acked = self.acks.get(actor, 0)
            if self.manual_ack and acked > sent_ack:
                send_frame(conn, "ack", acked)  # (acknowledges every batch up to it)
                sent_ack, last_sent = acked, time.monotonic()
            saved = self.saved.get(actor, 0)
            if saved > sent_saved:
                send_frame(conn, "saved", saved)
                sent_saved, last_sent = saved, time.monotonic()
            if self._stopping.is_set() and not stop_sent:
                send_frame(conn, "stop", 0)
                stop_sent, last_sent = True, time.monotonic()
            if time.monotonic() - last_sent >= self.heartbeat:
                send_frame(conn, "heartbeat", 0)
                last_sent = time.monotonic()
            if not conn.poll(min(0.05, self.heartbeat)):
                if time.monotonic() - last_heard > self.timeout:
                    raise TimeoutError(f"nothing heard for {self.timeout} s")
                continue
            kind, seq, _, message = recv_frame(conn, self.timeout, self.max_frame_bytes)
            last_heard = time.monotonic()
            if kind == "batch":
                try:
                    counted_already = self._receive(actor, seq, message)
                except BatchRefused as e:  # tell the actor why: resending the same batch would not help
                    self._tell_refused(conn, seq, e.reason)
                    raise
                if counted_already or not self.manual_ack:
                    send_frame(conn, "ack", seq)
                    last_sent = time.monotonic()
            elif kind != "heartbeat":
                raise FrameError(f"unexpected {kind!r} frame from an actor")

    def _tell_refused(self, conn, seq: int, reason: str) -> None:
        """A ``refused`` frame, then the actor's frames still on the way read and dropped until it
        hangs up (at most ``timeout`` s): closing with unread bytes would reset the connection, and
        a reset may discard the refused frame before the actor reads it."""
        try:
            send_frame(conn, "refused", seq, {"reason": np.array(reason[:MAX_REASON])})
            end = time.monotonic() + self.timeout
            while time.monotonic() < end:
                if conn.poll(0.05):
                    conn.recv_bytes(self.max_frame_bytes)
        except (EOFError, OSError):
            pass

    def _receive(self, actor, seq, message):
        with self._lock:
            last = self.last_seq.get(actor, 0)
            if seq <= last:
                self.duplicates += 1        # a resend after a lost ack: ack again, count nothing
                return True
            if seq != last + 1:
                raise FrameError(f"batch {seq} from {actor!r} after batch {last}: batches were skipped")
            try:
                self.on_batch(actor, seq, message)
            except ValueError as e:
                raise BatchRefused(seq, str(e)) from None
            self.last_seq[actor] = seq
            if not self.durable:
                self.saved[actor] = seq
            self.counted += 1
            return False

    def close(self, wait: float = 5.0) -> None:
        """Stop accepting, drop every connection, and wait for the threads (at most ``wait`` s)."""
        self._closing.set()
        try:  # wake the accept() blocked in the accepter thread
            socket.create_connection(self.address, timeout=1.0).close()
        except OSError:
            pass
        self._accepter.join(wait)
        self._listener.close()
        for t in list(self._threads):
            t.join(wait)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
