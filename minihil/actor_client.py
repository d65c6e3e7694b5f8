"""The actor's end of the wire (HIL-SERL Section 3.2, Fig. 2): an outbox, acks, reconnects.

An actor hands each TransitionBatch to ``ActorClient.send``; the client numbers it (1, 2, 3, ...)
and keeps it in its outbox until the learner acknowledges it (or, with ``keep_until_saved``,
until the learner's checkpoint holds it). When the learner is gone the outbox stays, and the
client reconnects with exponential backoff; the learner's welcome then says which batches it
already counted, and the rest are sent again, in order. Snapshots (ParamSnapshot) come back the
other way; ``take_params`` hands out the newest. The frames are ``minihil.frames``', the
connection ``minihil.channel``'s; ``minihil.transport`` is the learner's end.
"""
import queue
import threading
import time
from collections import OrderedDict
from multiprocessing.connection import AuthenticationError

from minihil.channel import _log, check_address, connect, recv_frame, send_frame
from minihil.frames import MAX_ACTOR_ID, MAX_FRAME_BYTES, MAX_REASON, FrameError, make_frame

REFUSED_EXIT = 3   # python -m minihil.actor's exit code when the learner refused it (a restart would not help)


class RefusedByLearner(ValueError):
    """The learner refused this actor (its key, or one of its batches): retrying would not help."""


class ActorClient:
    """The actor's end: an outbox of batches kept until acknowledged (or saved), across reconnects.

    Every connect, read and write is under ``timeout``. When the learner is gone, batches stay in
    ``outbox`` and the client reconnects with exponential backoff (``backoff``: first and largest
    delay in seconds; no jitter, so runs stay reproducible); on reconnect, the learner's welcome
    says which batches it already counted, and the rest are sent again in order (``_line_up``:
    numbered after the learner's count, whatever the learner remembers). The outbox is not
    bounded here: the actor decides when to wait (``unacked``, ``pending``); ``minihil.roles``
    waits at ``--actor-lead`` unacknowledged transitions, and the acknowledged ones kept until
    saved are at most the learner's ``--checkpoint-every`` transitions.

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
        if not actor_id or len(actor_id) > MAX_ACTOR_ID or not actor_id.isprintable():
            raise ValueError(f"actor_id must be 1..{MAX_ACTOR_ID} printable characters, got {actor_id[:100]!r}")
        self.address, self.actor_id, self.authkey = address, actor_id, authkey
        self.heartbeat, self.timeout, self.backoff = heartbeat, timeout, backoff
        self.max_frame_bytes, self.log, self.keep_until_saved = max_frame_bytes, log, keep_until_saved
        self.outbox = OrderedDict()   # seq -> TransitionBatch, sent or not, until acknowledged/saved
        self.next_seq = 1
        self.acked = []               # sequence numbers acknowledged, in order (each once per numbering)
        self.welcome = None           # the entries of the last welcome frame (the learner's)
        self.stopped = False          # the learner said the run is over
        self.refused = None           # why the learner refused our key or a batch (retrying would not help)
        self.batch_refused = False    # a batch was refused: the client stops (no reconnect)
        self.connects = 0
        self._queue = queue.SimpleQueue()   # batches handed to send(), not yet in the outbox
        self.params = None            # the newest ParamSnapshot not yet taken by take_params
        self._params_lock = threading.Lock()
        self._acked_kept = set()      # acknowledged batches still in the outbox (kept until saved)
        self._acked_once = set()      # every number in ``acked`` (a learner restarted from its
                                      # checkpoint acknowledges some batches a second time)
        self._conn = None
        self._retry_at, self._delay = 0.0, backoff[0]
        self._failures = 0            # connection attempts failed in a row (logged 1st, 2nd, 4th, 8th, ...)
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
        if (self._conn is None and time.monotonic() >= self._retry_at and not self.stopped
                and not self.batch_refused):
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
                if self.batch_refused:  # (hang up: the learner waits for it before it closes)
                    self._drop("refused")
                    return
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
                self._note_acked(s)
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
        elif kind == "refused":  # the learner will hang up; the same batch again would be refused again
            reason = str(message.get("reason", ""))[:MAX_REASON]
            self.refused = f"the learner at {self.address[0]}:{self.address[1]} refused batch {seq}: {reason}"
            self.batch_refused = True
            self.log(self.refused)
        elif kind != "heartbeat":
            raise FrameError(f"unexpected {kind!r} frame from the learner")

    def _forget(self, saved: int) -> None:
        """Drop every batch up to ``saved`` (the learner's checkpoint holds them)."""
        for seq in [s for s in self.outbox if s <= saved]:
            del self.outbox[seq]
            self._acked_kept.discard(seq)
            self._note_acked(seq)

    def _note_acked(self, seq: int) -> None:
        if seq not in self._acked_once:
            self._acked_once.add(seq)
            self.acked.append(seq)

    def _write(self, frame: bytes) -> None:
        try:
            self._conn.send_bytes(frame)
            self._last_sent = time.monotonic()
        except OSError as e:
            self._drop(f"send failed ({type(e).__name__}: {e})")

    def _connect(self) -> None:
        conn, said_hello = None, False
        try:
            conn = connect(self.address, self.authkey, self.timeout)
            send_frame(conn, "hello", 0, None, self.actor_id)
            said_hello = True
            kind, counted, _, welcome = recv_frame(conn, self.timeout, self.max_frame_bytes)
            if kind != "welcome":
                raise FrameError(f"expected a welcome frame, got {kind!r}")
        except (AuthenticationError, FrameError, TimeoutError, EOFError, OSError) as e:
            if conn is not None:
                conn.close()
            if isinstance(e, AuthenticationError):
                self.refused = f"the learner at {self.address[0]}:{self.address[1]} refused the key ({e})"
            why = f"{type(e).__name__}: {e}"
            if said_hello and isinstance(e, EOFError):
                why = (f"it hung up after our hello; its log says why, e.g. an actor with the id "
                       f"{self.actor_id!r} is connected already")
            self._retry_at = time.monotonic() + self._delay
            self._failures += 1
            if self._failures & (self._failures - 1) == 0:  # a power of two: a few lines, however long
                self.log(f"cannot reach the learner at {self.address[0]}:{self.address[1]} ({why}); "
                         f"retrying every {self.backoff[1]:g} s at most (attempt {self._failures})")
            self._delay = min(2 * self._delay, self.backoff[1])
            return
        saved = int(welcome.pop("saved", counted))
        first_welcome = self.connects == 0
        self._conn, self._delay, self.welcome = conn, self.backoff[0], welcome
        self._failures = 0
        self._last_heard = self._last_sent = time.monotonic()
        self.connects += 1
        self._line_up(counted, saved, first_welcome)
        for seq, message in list(self.outbox.items()):
            if self._conn is None:
                break
            if seq > counted:  # (counted, not yet saved: kept, but this learner has it)
                self._write(make_frame("batch", seq, message, self.actor_id))

    def _line_up(self, counted: int, saved: int, first_welcome: bool) -> None:
        """Make the outbox agree with a welcome: ``counted`` (the last batch the learner counted
        from this id) and ``saved`` (the last in its checkpoint). Afterwards the first batch this
        learner lacks is numbered ``counted + 1``, so it is neither taken for a resend (and
        dropped) nor refused as a gap (and resent forever)."""
        where = f"the learner at {self.address[0]}:{self.address[1]}"
        if counted >= self.next_seq or (first_welcome and counted):
            # Batches this client never sent (on a first welcome, any at all): an earlier actor
            # with this id (a restarted process) sent them. Ours follow them.
            self._renumber(counted, f"{where} already counted {counted} batches from {self.actor_id!r} (an "
                                    f"earlier actor with this id)")
            return
        # counted, but the ack was lost (and, keeping until saved, only what the checkpoint holds)
        self._forget(saved if self.keep_until_saved else counted)
        # a learner restarted from its checkpoint has acknowledged nothing after ``counted``
        self._acked_kept = {s for s in self._acked_kept if s <= counted}
        first_lacking = next((s for s in self.outbox if s > counted), self.next_seq)
        if first_lacking > counted + 1:
            # The learner holds less than this client forgot: it was restarted from an older
            # checkpoint, or an earlier actor with this id died with batches counted only by a
            # learner that died too. No one has them any more: say so, and go on after them.
            self._renumber(counted, f"{where} holds batches up to {counted} from {self.actor_id!r} and "
                                    f"batches {counted + 1}..{first_lacking - 1} are no longer here (lost "
                                    f"with an earlier actor or learner)")

    def _renumber(self, counted: int, why: str) -> None:
        """Number the outbox (and the batches to come) from ``counted + 1``."""
        first = next(iter(self.outbox), self.next_seq)
        offset = counted + 1 - first                  # the oldest batch kept -> counted + 1
        self.outbox = OrderedDict((seq + offset, m) for seq, m in self.outbox.items())
        self._acked_kept = set()  # (a new learner life: nothing of ours was acknowledged)
        self._acked_once = set()  # (numbers acknowledged before meant other batches)
        self.next_seq += offset
        self.log(f"{why}; numbering this actor's batches from {counted + 1}")

    def _drop(self, reason: str) -> None:
        if self._conn is not None:
            self._conn.close()
            self._conn = None
            if not self.stopped and not self.batch_refused:  # (after a stop or refused frame the learner hangs up)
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
