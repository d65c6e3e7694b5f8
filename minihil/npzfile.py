"""Reading the .npz files minihil writes (weights, buffers, checkpoints), safely, in one place.

Every loader of minihil goes through :func:`read_npz`, so that a damaged, truncated, empty or
foreign file always gives the same kind of message: a ``ValueError`` that names the file, says
what is wrong with it and what was expected, instead of a ``KeyError``, ``BadZipFile``,
``EOFError`` or a silent load of garbage.

What is checked, in this order (nothing large is allocated before the shape checks):

1. the path exists, is a file, and is not empty;
2. it is a zip archive of ``.npy`` members; each member's header is read (a few hundred bytes)
   and its dtype must be plain numbers, bools or text (never Python objects: nothing is ever
   unpickled), and its shape must fit in the bytes the member really holds, so a header that
   claims a huge shape (a 3 TiB array in a 1 KB file) is refused before any memory is reserved;
3. ``expect`` (optional): the names, shapes and dtype kinds the caller needs, checked on the
   headers, again before anything is read;
4. the arrays are read; floating-point arrays must be finite (``finite=True``): a network file
   with NaN or inf weights would otherwise load and give NaN (or a reward of 0 forever).

Writing is ``nn.write_npz`` (atomic: a temporary file, then a rename).
"""
import math
import os
import zipfile

import numpy as np

ALLOWED_KINDS = "biufU"      # bool, int, uint, float, unicode text (JSON metadata)
MAX_COMPRESSED_BYTES = 2**31  # a compressed member may claim at most this much when inflated


class Refused(Exception):
    """A problem found while checking an archive; ``read_npz`` turns it into the ValueError that
    names the file, ``frames.read_frame`` into a FrameError."""


_Refused = Refused  # (the old, private name)


def _header(z, info):
    """(shape tuple, dtype, header length in bytes) of one .npy member, reading only its header."""
    with z.open(info) as f:
        version = np.lib.format.read_magic(f)
        if version == (1, 0):
            shape, _, dtype = np.lib.format.read_array_header_1_0(f)
        elif version == (2, 0):
            shape, _, dtype = np.lib.format.read_array_header_2_0(f)
        else:
            raise _Refused(f"array {info.filename!r} uses .npy format version {version}, "
                           f"expected 1.0 or 2.0")
        return tuple(shape), np.dtype(dtype), f.tell()


def _check_member(info, shape, dtype, header_len, file_size):
    name = info.filename[:-4]
    if dtype.hasobject or dtype.kind not in ALLOWED_KINDS or dtype.fields is not None:
        raise _Refused(f"array {name!r} has dtype {dtype}, expected numbers, bools or text "
                       f"(Python objects are never unpickled)")
    if any(not isinstance(n, int) or n < 0 for n in shape):
        raise _Refused(f"array {name!r} has an invalid shape {shape}")
    nbytes = math.prod(shape) * dtype.itemsize
    held = info.file_size - header_len
    if nbytes != held:
        raise _Refused(f"array {name!r} claims shape {shape} ({nbytes} bytes of {dtype}) but holds "
                       f"{held} bytes: the file is truncated or damaged")
    if info.compress_type == zipfile.ZIP_STORED:
        if info.header_offset + info.compress_size > file_size:
            raise _Refused(f"array {name!r} runs past the end of the file: the file is truncated")
    elif nbytes > MAX_COMPRESSED_BYTES:
        raise _Refused(f"array {name!r} claims {nbytes} bytes once decompressed, more than the "
                       f"{MAX_COMPRESSED_BYTES} accepted")


def _check_expected(headers, expect):
    missing = sorted(set(expect) - set(headers))
    if missing:
        raise _Refused(f"missing arrays {missing}")
    for name, (shape, kinds) in expect.items():
        got_shape, got_dtype = headers[name]
        if shape is not None and tuple(got_shape) != tuple(shape):
            raise _Refused(f"array {name!r} has shape {got_shape}, expected {tuple(shape)}")
        if kinds is not None and got_dtype.kind not in kinds:
            raise _Refused(f"array {name!r} has dtype {got_dtype}, expected one of the kinds {kinds!r} "
                           f"(f: float, i/u: integer, b: bool, U: text)")


def check_members(z, size: int, stored_only: bool = False) -> dict:
    """Check the header of every member of the open ``zipfile.ZipFile`` ``z`` (an archive of
    ``size`` bytes), reading a few hundred bytes each: ``.npy`` members only (and with
    ``stored_only`` none compressed), plain dtypes, shapes that fit the bytes held. Returns
    ``{name: (shape, dtype)}``; raises ``Refused`` naming the member and what is wrong."""
    headers = {}
    for info in z.infolist():
        if not info.filename.endswith(".npy"):
            raise Refused(f"entry {info.filename!r} is not an .npy array")
        if stored_only and info.compress_type != zipfile.ZIP_STORED:
            raise Refused(f"entry {info.filename!r} is compressed; expected stored members")
        shape, dtype, header_len = _header(z, info)
        _check_member(info, shape, dtype, header_len, size)
        headers[info.filename[:-4]] = (shape, dtype)
    return headers


def read_npz(path, kind="file", fix="", expect=None, finite=True, allow_extra=True):
    """All arrays of the .npz file ``path``, checked; ValueError naming the file otherwise.

    Args:
        path: str or os.PathLike.
        kind: what the file is, for messages ("backbone weights", "replay buffer").
        fix: what to do about a bad file, appended to messages ("regenerate it with ...").
        expect: optional ``{name: (shape or None, dtype kinds str or None)}``, checked on the
            headers before any array is read (kinds as ``np.dtype.kind``: "f", "iu", "U", ...).
        finite: refuse NaN/inf in floating-point arrays.
        allow_extra: when False (and ``expect`` is given), names not in ``expect`` are refused.
    Returns ``{name: ndarray}``.
    Raises TypeError when ``path`` is not a path; ValueError for every problem of the file.
    """
    if not isinstance(path, (str, os.PathLike)):
        raise TypeError(f"{kind}: path must be a str or os.PathLike, got {type(path).__name__}")
    path = os.fspath(path)
    suffix = f"; {fix}" if fix else ""
    where = f"{kind} {path}"
    if not os.path.exists(path):
        raise ValueError(f"{where}: not found{suffix}")
    if not os.path.isfile(path):
        raise ValueError(f"{where}: not a regular file{suffix}")
    try:
        size = os.path.getsize(path)
        if size == 0:
            raise _Refused("empty: 0 bytes")
        if not zipfile.is_zipfile(path):
            raise _Refused("not a zip archive (truncated, damaged, or not written by minihil)")
        with zipfile.ZipFile(path) as z:
            headers = check_members(z, size)
            if expect is not None:
                _check_expected(headers, expect)
                extra = sorted(set(headers) - set(expect))
                if extra and not allow_extra:
                    raise _Refused(f"it holds unexpected arrays {extra}")
        with np.load(path, allow_pickle=False) as f:
            arrays = {k: f[k] for k in f.files}
    except _Refused as e:
        raise ValueError(f"{where}: not a readable .npz file ({e}); expected a .npz archive of "
                         f"arrays written by minihil{suffix}") from None
    except (MemoryError, KeyboardInterrupt):
        raise
    except Exception as e:  # BadZipFile, EOFError, OSError, zlib.error, a bad header (ValueError)...
        raise ValueError(f"{where}: not a readable .npz file ({type(e).__name__}: {e}); expected a .npz "
                         f"archive of arrays written by minihil{suffix}") from None
    if finite:
        for name, a in arrays.items():
            if a.dtype.kind == "f" and not np.isfinite(a).all():
                raise ValueError(f"{where}: array {name!r} holds non-finite values (NaN or inf); "
                                 f"expected finite numbers{suffix}")
    return arrays
