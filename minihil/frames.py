"""The frames between an actor and a learner process (HIL-SERL Section 3.2, Fig. 2): versioned npz.

Every value that crosses between the two roles, over a socket (``minihil.transport``) or through
Ray (``minihil.ray_roles``), is the bytes of one frame: a message of ``minihil.actor`` (a
TransitionBatch, a ParamSnapshot, or nothing) encoded by ``actor.encode`` (``.npz``, read back
with ``allow_pickle=False``) plus four header entries: ``frame/type`` (text), ``frame/protocol``
(int64, must equal ``PROTOCOL``), ``frame/seq`` (int64, the sequence number) and ``frame/actor``
(text, the sender's id, or empty; at most ``MAX_SENDER`` printable characters: an actor id of
at most ``MAX_ACTOR_ID``, and ``@session`` on Ray).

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
    ``refused``   learner -> actor, ``frame/seq``: the batch the learner refused, the entry
                  ``reason`` (text, at most ``MAX_REASON`` characters) why; the learner then hangs
                  up, and the actor stops: it would send the same batch again
    ``heartbeat`` either way, when nothing else was sent for ``heartbeat`` seconds

``read_frame`` refuses anything else with a ``FrameError``: bytes that are not a zip of ``.npy``
members, a compressed member (a frame could inflate past its length), a member whose header
claims more than it holds, object arrays (never unpickled), a wrong protocol version, an unknown
type, a sender longer than ``MAX_SENDER`` or not printable, and a batch without the
TransitionBatch entries or whose entries disagree on T. Texts from a peer appear in errors and
logs cut to a few dozen characters (``short``).
"""
import io
import zipfile

import numpy as np

from minihil import npzfile
from minihil.actor import decode, encode

PROTOCOL = 3                       # bump when a frame's meaning changes (2: saved, stop, welcome entries; 3: refused)
MAX_FRAME_BYTES = 256 * 2**20       # a frame larger than this is refused before it is read
MAX_HELLO_BYTES = 4096              # the first frame of a peer not yet known (a hello is about 1.3 KB)
MAX_ACTOR_ID = 64                   # characters of an actor id
MAX_SENDER = MAX_ACTOR_ID + 32      # characters of frame/actor (Ray's batches say <actor id>@<session>)
MAX_REASON = 1000                   # characters of a refused frame's reason
TYPES = ("hello", "welcome", "batch", "ack", "saved", "params", "stop", "refused", "heartbeat")
BATCH_KEYS = ("action", "reward", "mask", "done", "intervened")


class FrameError(ValueError):
    """A frame that is not a valid minihil frame (malformed, truncated, oversized, wrong version)."""


def make_frame(kind: str, seq: int, message=None, actor: str = "") -> bytes:
    """The bytes of one frame: ``message`` (dict of arrays, may be None) plus the header."""
    message = message or {}
    if any(k.startswith("frame/") for k in message):
        raise ValueError("message keys may not start with 'frame/' (the frame header's names)")
    return encode({**message, "frame/type": np.array(kind), "frame/protocol": np.array(PROTOCOL, np.int64),
                   "frame/seq": np.array(seq, np.int64), "frame/actor": np.array(actor)})


def short(text, n: int = 60) -> str:
    """``repr(text)`` cut to about ``n`` characters, saying how long it was: a peer's text in a log."""
    text = str(text)
    if len(text) <= n:
        return repr(text)
    return f"{text[:n]!r}... ({len(text)} characters)"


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
        raise FrameError(f"unknown frame type {short(kind)}, expected one of {TYPES}")
    seq = _scalar(arrays, "frame/seq", "iu")
    actor = _scalar(arrays, "frame/actor", "U")
    if len(actor) > MAX_SENDER or not actor.isprintable():
        raise FrameError(f"the sender {short(actor)} is not 0..{MAX_SENDER} printable characters")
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
        raise FrameError(f"batch frame entries disagree on the number of transitions: {str(lengths)[:300]}")
