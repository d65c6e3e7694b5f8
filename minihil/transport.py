"""Actor and learner in separate processes on one machine (HIL-SERL Section 3.2, Fig. 2): the wire.

The actor sends TransitionBatch messages to the learner and the learner sends ParamSnapshot
messages back (both described in ``minihil.actor``). This module carries them over the standard
library's ``multiprocessing.connection``, with nothing ever unpickled:

* a frame is one ``send_bytes`` record (a length, then the bytes), read with ``recv_bytes`` and a
  maximum length (``recv()`` is never used: it unpickles);
* the bytes of a frame are a message encoded by ``actor.encode`` (``.npz``, read back with
  ``allow_pickle=False``) plus three header entries: ``frame/type`` (text), ``frame/protocol``
  (int64, must equal ``PROTOCOL``) and ``frame/seq`` (int64, the sequence number);
* the peers authenticate with the HMAC challenge of ``multiprocessing.connection`` (the same
  ``deliver_challenge``/``answer_challenge`` that ``Listener``/``Client`` run when given an
  ``authkey``), run here by hand after a read timeout is set on the socket, so that a peer that
  connects and says nothing cannot hang the handshake;
* every read has a timeout: ``poll(timeout)`` before a frame, and a socket read timeout
  (``SO_RCVTIMEO``) inside one, so a peer that stops half-way through a frame is dropped too.

Frame types:
    ``hello``     actor -> learner, first frame; ``frame/actor`` names the actor (its id)
    ``welcome``   learner -> actor; ``frame/seq`` is the last batch counted from this actor, the
                  entry ``saved`` the last one in the learner's checkpoint; any other entries
                  are the learner's (``Server(welcome=...)``: the run's settings, for example)
    ``batch``     actor -> learner, a TransitionBatch; ``frame/seq`` = 1, 2, 3, ... per actor
    ``ack``       learner -> actor, ``frame/seq``: every batch up to it received (counted or duplicates)
    ``saved``     learner -> actor, ``frame/seq``: every batch up to it is in the learner's
                  checkpoint (at once after the ack, unless the server is ``durable``)
    ``params``    learner -> actor, a ParamSnapshot
    ``stop``      learner -> actor, the run is over: the actor may exit
    ``heartbeat`` either way, when nothing else was sent for ``heartbeat`` seconds

Counting once: the learner counts batch ``seq`` of an actor only when it is the next one
(last counted + 1); an older one (a resend after a lost ack) is acknowledged again but not
counted; a newer one (a gap) is a protocol error. ``Server.state_dict`` holds the last counted
sequence number of each actor, to be saved with the learner's checkpoint, so that a restarted
learner still counts every batch once. Losing nothing: an actor that keeps each batch until it is
``saved`` (``ActorClient(keep_until_saved=True)``) resends, after a learner restarted from its
checkpoint, every batch that the checkpoint does not hold, however many were acknowledged.
"""
import io
import ipaddress
import os
import queue
import socket
import stat
import struct
import sys
import threading
import time
import zipfile
from collections import OrderedDict
from multiprocessing.connection import (AuthenticationError, Connection, Listener, answer_challenge,
                                        deliver_challenge)

import numpy as np

from minihil import npzfile
from minihil.actor import decode, encode

PROTOCOL = 2                       # bump when a frame's meaning changes (2: saved, stop, the welcome's entries)
MAX_FRAME_BYTES = 256 * 2**20       # a frame larger than this is refused before it is read
AUTHKEY_ENV = "MINIHIL_AUTHKEY"     # the environment variable that may hold the key
MIN_AUTHKEY_BYTES = 16
DEFAULT_HOST = "127.0.0.1"
BACKLOG = 16                        # connections waiting to be accepted
TYPES = ("hello", "welcome", "batch", "ack", "saved", "params", "stop", "heartbeat")
BATCH_KEYS = ("action", "reward", "mask", "done", "intervened")


class FrameError(ValueError):
    """A frame that is not a valid minihil frame (malformed, truncated, oversized, wrong version)."""


def _log(text: str) -> None:
    print(f"minihil.transport: {text}", file=sys.stderr, flush=True)


# ----------------------------------------------------------------------------------------------
# Keys and addresses

def load_authkey(path=None, environ=None):
    """The shared key (bytes), from the file ``path`` if given, else from ``$MINIHIL_AUTHKEY``.

    Never from a command line (other users see it in ``ps``) or a config file. Returns None when
    neither is set. The file must be readable by its owner only (like ssh keys) and, like the
    variable, hold at least ``MIN_AUTHKEY_BYTES`` bytes (a trailing newline is dropped).
    """
    environ = os.environ if environ is None else environ
    if path is not None:
        path = os.fspath(path)
        try:
            mode = os.stat(path).st_mode
            with open(path, "rb") as f:
                key = f.read().rstrip(b"\r\n")
        except OSError as e:
            raise ValueError(f"--authkey-file {path}: cannot read it ({e.strerror}); expected a file "
                             f"holding the shared key") from None
        if mode & (stat.S_IRWXG | stat.S_IRWXO):
            raise ValueError(f"--authkey-file {path}: readable by others (mode {stat.filemode(mode)}); "
                             f"expected a file only its owner can read: chmod 600 {path}")
        where = f"--authkey-file {path}"
    elif environ.get(AUTHKEY_ENV):
        key, where = environ[AUTHKEY_ENV].encode(), f"${AUTHKEY_ENV}"
    else:
        return None
    if len(key) < MIN_AUTHKEY_BYTES:
        raise ValueError(f"{where}: the key has {len(key)} bytes, expected at least {MIN_AUTHKEY_BYTES} "
                         f"(e.g. python -c 'import secrets; print(secrets.token_hex(32))')")
    return key


def is_loopback(host: str) -> bool:
    """True for ``localhost`` and loopback IP literals (127.x.x.x, ::1); names are not resolved."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_address(address, authkey) -> tuple:
    """``(host, port)`` checked: a port in 0..65535, and a key for any non-loopback host."""
    if not (isinstance(address, tuple) and len(address) == 2 and isinstance(address[0], str)
            and isinstance(address[1], int) and 0 <= address[1] <= 65535):
        raise ValueError(f"address must be (host str, port int in 0..65535), got {address!r}")
    if authkey is None and not is_loopback(address[0]):
        raise ValueError(f"address {address[0]}:{address[1]} is not a loopback address and no key is "
                         f"set: anyone on the network could feed the learner; give a key with "
                         f"--authkey-file or ${AUTHKEY_ENV}, or listen on {DEFAULT_HOST}")
    if authkey is not None and (not isinstance(authkey, bytes) or len(authkey) < MIN_AUTHKEY_BYTES):
        raise ValueError(f"authkey must be bytes of length >= {MIN_AUTHKEY_BYTES}")
    return address


# ----------------------------------------------------------------------------------------------
# Frames

def make_frame(kind: str, seq: int, message=None, actor: str = "") -> bytes:
    """The bytes of one frame: ``message`` (dict of arrays, may be None) plus the header."""
    message = message or {}
    if any(k.startswith("frame/") for k in message):
        raise ValueError("message keys may not start with 'frame/' (the frame header's names)")
    return encode({**message, "frame/type": np.array(kind), "frame/protocol": np.array(PROTOCOL, np.int64),
                   "frame/seq": np.array(seq, np.int64), "frame/actor": np.array(actor)})


def _scalar(arrays: dict, name: str, kinds: str):
    a = arrays.get(name)
    if a is None or a.shape != () or a.dtype.kind not in kinds:
        raise FrameError(f"header entry {name!r} is missing or not a scalar of kind {kinds!r}")
    return a.item()


def read_frame(data: bytes) -> tuple:
    """``(type, seq, actor, message)`` from the bytes of a frame; FrameError for anything wrong.

    The members must be stored, not compressed (``actor.encode`` never compresses), and each
    header's shape must match the bytes the member holds (``npzfile``'s checks, read before any
    array), so a frame never takes more memory than its length: ``recv_bytes`` bounded that.
    """
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as z:
            # the checks of every minihil loader: plain dtypes, a shape that fits the bytes held
            npzfile.check_members(z, len(data), stored_only=True)
        arrays = decode(data)
    except npzfile.Refused as e:
        raise FrameError(str(e)) from None
    except Exception as e:  # BadZipFile, EOFError, ValueError (object arrays, bad headers), ...
        raise FrameError(f"not a readable .npz frame ({type(e).__name__}: {e})") from None
    protocol = _scalar(arrays, "frame/protocol", "iu")
    if protocol != PROTOCOL:
        raise FrameError(f"protocol version {protocol}, expected {PROTOCOL}")
    kind = _scalar(arrays, "frame/type", "U")
    if kind not in TYPES:
        raise FrameError(f"unknown frame type {kind!r}, expected one of {TYPES}")
    seq = _scalar(arrays, "frame/seq", "iu")
    actor = _scalar(arrays, "frame/actor", "U")
    message = {k: v for k, v in arrays.items() if not k.startswith("frame/")}
    if kind == "batch":
        _check_batch(message)
    return kind, int(seq), actor, message


def _check_batch(message: dict) -> None:
    """A TransitionBatch's transition entries exist and share their first dimension T."""
    missing = [k for k in BATCH_KEYS if k not in message]
    if missing:
        raise FrameError(f"batch frame lacks {missing}, expected a TransitionBatch (minihil.actor)")
    lengths = {k: (message[k].shape[:1] or (None,))[0] for k in message if not k.startswith("episode/")
               and k != "policy_version"}
    if len(set(lengths.values())) != 1:
        raise FrameError(f"batch frame entries disagree on the number of transitions: {lengths}")


def set_timeouts(conn, seconds: float) -> None:
    """A kernel read/write timeout on ``conn``'s socket, so no read can block for longer."""
    tv = struct.pack("ll", int(seconds), int((seconds % 1) * 1e6))
    s = socket.socket(fileno=os.dup(conn.fileno()))
    try:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVTIMEO, tv)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDTIMEO, tv)
    finally:
        s.close()


def recv_frame(conn, timeout: float, max_bytes: int = MAX_FRAME_BYTES) -> tuple:
    """The next frame of ``conn`` as ``read_frame`` gives it.

    Raises TimeoutError when nothing arrives within ``timeout`` seconds, FrameError for a frame
    longer than ``max_bytes`` or not valid, EOFError/OSError when the peer is gone.
    """
    if not conn.poll(timeout):
        raise TimeoutError(f"no frame within {timeout} s")
    try:
        data = conn.recv_bytes(max_bytes)
    except OSError as e:
        if str(e) == "bad message length":
            raise FrameError(f"frame longer than the {max_bytes} bytes accepted") from None
        if isinstance(e, BlockingIOError):  # SO_RCVTIMEO inside a frame
            raise TimeoutError(f"frame stalled for {timeout} s before its end (truncated)") from None
        raise
    if data.startswith(b"#CHALLENGE#"):  # multiprocessing.connection's HMAC challenge: a keyed peer
        raise AuthenticationError("the peer asks for a key (an HMAC challenge) and none is set here")
    return read_frame(data)


def send_frame(conn, kind: str, seq: int, message=None, actor: str = "") -> None:
    conn.send_bytes(make_frame(kind, seq, message, actor))


def connect(address, authkey=None, timeout: float = 5.0):
    """A connection to a ``Server``: a TCP connect and the HMAC challenge, both under ``timeout``."""
    check_address(address, authkey)
    # What Client(address) does for a TCP address, plus a timeout on connect (a listener whose
    # queue is full would otherwise hold connect() for minutes); no authkey here: the handshake
    # below runs once a read timeout is set.
    sock = socket.create_connection(address, timeout=timeout)
    sock.setblocking(True)
    conn = Connection(sock.detach())
    try:
        set_timeouts(conn, timeout)
        if authkey is not None:
            answer_challenge(conn, authkey)   # the order of multiprocessing.connection.Client
            deliver_challenge(conn, authkey)
    except BaseException:
        conn.close()
        raise
    return conn


# ----------------------------------------------------------------------------------------------
# The learner's side

class Server:
    """Serves any number of actors: takes their batches, acknowledges them, sends snapshots.

    One thread per connection (plus one that accepts). Threads, not one ``select`` loop, because
    the handshake and a frame's body are blocking reads: with a thread each, a slow or hostile
    peer holds up only its own thread for at most ``timeout`` seconds, and the code reads top to
    bottom. Batches reach ``on_batch`` one at a time (a lock), so the learner needs no locking.

    Args:
        on_batch: ``(actor_id, seq, message) -> None``, called once per counted batch; a
            ValueError from it refuses the frame (logged, the peer disconnected, no ack).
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
        self.refused = []         # (peer, reason) of every dropped connection
        self.connected = {}       # actor id -> connections open now (after the welcome)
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
            t = threading.Thread(target=self._serve, args=(conn, peer), daemon=True, name=f"transport-{peer}")
            self._threads = [x for x in self._threads if x.is_alive()] + [t]
            t.start()

    def _refuse(self, peer, reason: str) -> None:
        with self._lock:
            self.refused.append((peer, reason))
        self.log(f"peer {peer[0]}:{peer[1]}: {reason}; disconnected")

    def _serve(self, conn, peer):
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
            kind, _, actor, _ = recv_frame(conn, self.timeout, self.max_frame_bytes)
            if kind != "hello" or not actor or len(actor) > 64 or not actor.isprintable():
                raise FrameError(f"first frame must be a hello with an actor id, got {kind!r} {actor!r}")
            with self._lock:
                counted, saved = self.last_seq.get(actor, 0), self.saved.get(actor, 0)
            send_frame(conn, "welcome", counted, {**self.welcome, "saved": np.array(saved, np.int64)})
            with self._lock:
                self.connected[actor] = self.connected.get(actor, 0) + 1
            try:
                self._exchange(conn, actor, saved)
            finally:
                with self._lock:
                    self.connected[actor] -= 1
                    if not self.connected[actor]:
                        del self.connected[actor]
            self.log(f"peer {peer[0]}:{peer[1]} ({actor}): server closing")
        except AuthenticationError as e:
            self._refuse(peer, f"authentication failed ({e})")
        except FrameError as e:
            self._refuse(peer, f"bad frame: {e}")
        except TimeoutError as e:
            self._refuse(peer, f"silent: {e}")
        except (EOFError, OSError) as e:
            self._refuse(peer, f"connection lost ({type(e).__name__}: {e})")
        finally:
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
                if self._receive(actor, seq, message) or not self.manual_ack:
                    send_frame(conn, "ack", seq)
                    last_sent = time.monotonic()
            elif kind != "heartbeat":
                raise FrameError(f"unexpected {kind!r} frame from an actor")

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
                raise FrameError(f"batch {seq} refused by the learner: {e}") from None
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


# ----------------------------------------------------------------------------------------------
# The actor's side

class ActorClient:
    """The actor's end: an outbox of batches kept until acknowledged (or saved), across reconnects.

    Every connect, read and write is under ``timeout``. When the learner is gone, batches stay in
    ``outbox`` and the client reconnects with exponential backoff (``backoff``: first and largest
    delay in seconds; no jitter, so runs stay reproducible); on reconnect, the learner's welcome
    says which batches it already counted, and the rest are sent again in order. The outbox is
    not bounded here: the actor decides when to wait (``pending``).

    Two ways to run it: single-threaded (the actor calls ``send`` after each ``collect`` and
    ``poll`` now and then; ``send`` polls too), or with ``start()``, a thread that does all the
    talking (connects, writes the queued batches, reads acks and snapshots, sends heartbeats even
    while the actor is busy stepping its env); the actor then only calls ``send``,
    ``take_params`` and reads ``stopped``.

    Args:
        address, authkey: as for ``Server``.
        actor_id: a name unique among the learner's actors (printable, <= 64 characters).
        keep_until_saved: keep each batch until the learner's checkpoint holds it (a ``saved``
            frame), not only until its ack: a learner restarted from that checkpoint gets again
            every batch it lost.
    """

    def __init__(self, address, actor_id: str, authkey=None, heartbeat=0.5, timeout=5.0, backoff=(0.05, 2.0),
                 max_frame_bytes=MAX_FRAME_BYTES, log=_log, keep_until_saved=False):
        check_address(address, authkey)
        if not actor_id or len(actor_id) > 64 or not actor_id.isprintable():
            raise ValueError(f"actor_id must be 1..64 printable characters, got {actor_id!r}")
        self.address, self.actor_id, self.authkey = address, actor_id, authkey
        self.heartbeat, self.timeout, self.backoff = heartbeat, timeout, backoff
        self.max_frame_bytes, self.log, self.keep_until_saved = max_frame_bytes, log, keep_until_saved
        self.outbox = OrderedDict()   # seq -> TransitionBatch, sent or not, until acknowledged/saved
        self.next_seq = 1
        self.acked = []               # sequence numbers acknowledged, in order
        self.welcome = None           # the entries of the last welcome frame (the learner's)
        self.stopped = False          # the learner said the run is over
        self.refused = None           # why the learner refused our key (retrying would not help)
        self.connects = 0
        self._queue = queue.SimpleQueue()   # batches handed to send(), not yet in the outbox
        self.params = None            # the newest ParamSnapshot not yet taken by take_params
        self._params_lock = threading.Lock()
        self._acked_kept = set()      # acknowledged batches still in the outbox (kept until saved)
        self._conn = None
        self._retry_at, self._delay = 0.0, backoff[0]
        self._last_sent = self._last_heard = 0.0
        self._thread, self._closing = None, threading.Event()

    @property
    def connected(self) -> bool:
        return self._conn is not None

    @property
    def pending(self) -> int:
        """Batches not yet acknowledged (or saved): in the outbox or still queued."""
        return len(self.outbox) + self._queue.qsize()

    @property
    def unacked(self) -> int:
        """Batches the learner has not acknowledged yet (queued, sent or to be resent)."""
        return len(self.outbox) - len(self._acked_kept) + self._queue.qsize()

    def send(self, message: dict):
        """Queue a TransitionBatch. Single-threaded: sent now if connected, and its sequence
        number returned (it shifts if the learner turns out to know an earlier actor with this id,
        ``_renumber``); with ``start()`` the thread sends it and numbers it, and None is returned.
        ``acked`` lists the numbers the learner acknowledged."""
        self._queue.put(message)
        if self._thread is not None:
            return None
        seq = self.next_seq
        self.poll(0.0)
        return seq

    def take_params(self):
        """The newest ParamSnapshot received since the last call, or None."""
        with self._params_lock:
            params, self.params = self.params, None
        return params

    def flush(self, timeout: float) -> bool:
        """Wait until every batch is acknowledged (or saved) or ``timeout`` s pass; True if none is pending."""
        end = time.monotonic() + timeout
        while self.pending and time.monotonic() < end:
            if self._thread is None:
                self.poll(min(0.05, max(0.0, end - time.monotonic())))
            else:
                time.sleep(0.01)
        return not self.pending

    def start(self) -> "ActorClient":
        """Talk to the learner from a thread of its own from now on (see the class docstring)."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._pump, daemon=True, name=f"client-{self.actor_id}")
            self._thread.start()
        return self

    def _pump(self):
        while not self._closing.is_set():
            self.poll(0.02)

    def poll(self, wait: float = 0.0) -> None:
        """Connect if due, send what was queued, read what has arrived (waiting up to ``wait`` s),
        send a heartbeat if due."""
        self._take_queued()
        if self._conn is None and time.monotonic() >= self._retry_at and not self.stopped:
            self._connect()
        if self._conn is None:
            time.sleep(min(wait, max(0.0, self._retry_at - time.monotonic())))
            return
        end = time.monotonic() + wait
        try:
            for _ in range(1000):  # a bounded number of frames per call, however fast they come
                if self._conn is None or not self._conn.poll(max(0.0, end - time.monotonic())):
                    break
                self._handle(*recv_frame(self._conn, self.timeout, self.max_frame_bytes))
                self._last_heard = time.monotonic()
            if self._conn is not None and time.monotonic() - self._last_heard > self.timeout:
                raise TimeoutError(f"nothing heard from the learner for {self.timeout} s")
            if self._conn is not None and time.monotonic() - self._last_sent >= self.heartbeat:
                self._write(make_frame("heartbeat", 0, None, self.actor_id))
        except (FrameError, TimeoutError, EOFError, OSError) as e:
            self._drop(f"{type(e).__name__}: {e}")

    def _take_queued(self) -> None:
        """Number the batches handed to ``send`` and put them in the outbox (sent if connected)."""
        while True:
            try:
                message = self._queue.get_nowait()
            except queue.Empty:
                return
            seq = self.next_seq
            self.outbox[seq] = message
            self.next_seq += 1
            if self._conn is not None:
                self._write(make_frame("batch", seq, message, self.actor_id))

    def _handle(self, kind, seq, _actor, message):
        if kind == "ack":  # every batch up to seq (one frame may acknowledge several)
            for s in [s for s in self.outbox if s <= seq and s not in self._acked_kept]:
                self.acked.append(s)
                if self.keep_until_saved:
                    self._acked_kept.add(s)
                else:
                    del self.outbox[s]
        elif kind == "saved":
            self._forget(seq)
        elif kind == "params":
            with self._params_lock:
                self.params = message
        elif kind == "stop":
            self.stopped = True
        elif kind != "heartbeat":
            raise FrameError(f"unexpected {kind!r} frame from the learner")

    def _forget(self, saved: int) -> None:
        """Drop every batch up to ``saved`` (the learner's checkpoint holds them)."""
        for seq in [s for s in self.outbox if s <= saved]:
            del self.outbox[seq]
            if seq in self._acked_kept:
                self._acked_kept.discard(seq)
            else:
                self.acked.append(seq)

    def _write(self, frame: bytes) -> None:
        try:
            self._conn.send_bytes(frame)
            self._last_sent = time.monotonic()
        except OSError as e:
            self._drop(f"send failed ({type(e).__name__}: {e})")

    def _connect(self) -> None:
        conn = None
        try:
            conn = connect(self.address, self.authkey, self.timeout)
            send_frame(conn, "hello", 0, None, self.actor_id)
            kind, counted, _, welcome = recv_frame(conn, self.timeout, self.max_frame_bytes)
            if kind != "welcome":
                raise FrameError(f"expected a welcome frame, got {kind!r}")
        except (AuthenticationError, FrameError, TimeoutError, EOFError, OSError) as e:
            if conn is not None:
                conn.close()
            if isinstance(e, AuthenticationError):
                self.refused = f"the learner at {self.address[0]}:{self.address[1]} refused the key ({e})"
            self._retry_at = time.monotonic() + self._delay
            self.log(f"cannot reach the learner at {self.address[0]}:{self.address[1]} "
                     f"({type(e).__name__}: {e}); retrying in {self._delay:.2f} s")
            self._delay = min(2 * self._delay, self.backoff[1])
            return
        saved = int(welcome.pop("saved", counted))
        self._conn, self._delay, self.welcome = conn, self.backoff[0], welcome
        self._last_heard = self._last_sent = time.monotonic()
        self.connects += 1
        if counted >= self.next_seq:
            self._renumber(counted)
        # counted, but the ack was lost (and, keeping until saved, only what the checkpoint holds)
        self._forget(saved if self.keep_until_saved else counted)
        for seq, message in list(self.outbox.items()):
            if self._conn is None:
                break
            if seq > counted:  # (counted, not yet saved: kept, but this learner has it)
                self._write(make_frame("batch", seq, message, self.actor_id))

    def _renumber(self, counted: int) -> None:
        """The learner counted more batches from this id than this client sent: they came from an
        earlier actor with the same id (a restarted process). Number ours after them, or the
        learner would take them for resends and drop them."""
        first = next(iter(self.outbox), self.next_seq)
        offset = counted + 1 - first                  # the oldest unacknowledged batch -> counted + 1
        self.outbox = OrderedDict((seq + offset, m) for seq, m in self.outbox.items())
        self._acked_kept = set()  # (a new learner life: nothing of ours was acknowledged)
        self.next_seq += offset
        self.log(f"the learner already counted {counted} batches from {self.actor_id!r} (an earlier "
                 f"actor with this id); numbering this actor's batches from {counted + 1}")

    def _drop(self, reason: str) -> None:
        if self._conn is not None:
            self._conn.close()
            self._conn = None
            if not self.stopped:  # (after a stop frame the learner hangs up: nothing is lost)
                self.log(f"lost the learner ({reason}); {len(self.outbox)} batches kept, reconnecting")
        self._retry_at = time.monotonic() + self._delay

    def close(self) -> None:
        """Stop the thread (if started) and hang up; the outbox stays as it is."""
        self._closing.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(self.timeout + 1.0)
        if self._conn is not None:
            self._conn.close()
            self._conn = None
