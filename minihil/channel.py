"""Keys, addresses and connections between an actor and a learner process (HIL-SERL Section 3.2).

The socket under ``minihil.transport``: the standard library's ``multiprocessing.connection``,
with nothing ever unpickled and no read without a time limit:

* a frame (``minihil.frames``) is one ``send_bytes`` record (a length, then the bytes), read with
  ``recv_bytes`` and a maximum length (``recv()`` is never used: it unpickles);
* the peers authenticate with the HMAC challenge of ``multiprocessing.connection`` (the same
  ``deliver_challenge``/``answer_challenge`` that ``Listener``/``Client`` run when given an
  ``authkey``), run here by hand after a read timeout is set on the socket, so that a peer that
  connects and says nothing cannot hang the handshake;
* every read has a timeout: ``poll(timeout)`` before a frame, and a socket read timeout
  (``SO_RCVTIMEO``) inside one, so a peer that stops half-way through a frame is dropped too;
* the key comes from a file only its owner can read, or from ``$MINIHIL_AUTHKEY``, never from a
  command line or a config file; a non-loopback address without a key is refused.
"""
import ipaddress
import os
import socket
import stat
import struct
import sys
from multiprocessing.connection import AuthenticationError, Connection, answer_challenge, deliver_challenge

from minihil.frames import MAX_FRAME_BYTES, FrameError, make_frame, read_frame

AUTHKEY_ENV = "MINIHIL_AUTHKEY"     # the environment variable that may hold the key
MIN_AUTHKEY_BYTES = 16
MAX_AUTHKEY_FILE_BYTES = 4096
DEFAULT_HOST = "127.0.0.1"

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
        key, where = _read_key_file(os.fspath(path)), f"--authkey-file {path}"
    elif environ.get(AUTHKEY_ENV):
        where = f"${AUTHKEY_ENV}"
        try:
            key = environ[AUTHKEY_ENV].encode()
        except UnicodeEncodeError:  # (os.environ keeps undecodable bytes as surrogates)
            raise ValueError(f"{where} is not UTF-8 text; expected a key of printable characters, e.g. "
                             f"python -c 'import secrets; print(secrets.token_hex(32))'") from None
    else:
        return None
    if len(key) < MIN_AUTHKEY_BYTES:
        raise ValueError(f"{where}: the key has {len(key)} bytes, expected at least {MIN_AUTHKEY_BYTES} "
                         f"(e.g. python -c 'import secrets; print(secrets.token_hex(32))')")
    return key


def _read_key_file(path: str) -> bytes:
    """The bytes of the key file ``path``: a regular file (a FIFO or a device would block or
    never end), readable by its owner only, of at most ``MAX_AUTHKEY_FILE_BYTES``."""
    try:
        # O_NONBLOCK: opening a FIFO does not wait for a writer; fstat then refuses it
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
    except OSError as e:
        raise ValueError(f"--authkey-file {path}: cannot read it ({e.strerror}); expected a file "
                         f"holding the shared key") from None
    try:
        mode = os.fstat(fd).st_mode
        if not stat.S_ISREG(mode):
            raise ValueError(f"--authkey-file {path}: not a regular file ({stat.filemode(mode)}); expected "
                             f"a file holding the shared key")
        if mode & (stat.S_IRWXG | stat.S_IRWXO):
            raise ValueError(f"--authkey-file {path}: readable by others (mode {stat.filemode(mode)}); "
                             f"expected a file only its owner can read: chmod 600 {path}")
        key = os.read(fd, MAX_AUTHKEY_FILE_BYTES + 1)  # (a regular file: one read holds it all)
    finally:
        os.close(fd)
    if len(key) > MAX_AUTHKEY_FILE_BYTES:
        raise ValueError(f"--authkey-file {path}: longer than {MAX_AUTHKEY_FILE_BYTES} bytes; expected a file "
                         f"holding the shared key")
    return key.rstrip(b"\r\n")


def is_loopback(host: str) -> bool:
    """True for ``localhost`` and loopback IP literals (127.x.x.x, ::1); names are not resolved."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def is_ipv6(host: str) -> bool:
    """True for an IPv6 literal (``::1``, ``[::1]``, ``fe80::1%eth0``): ``multiprocessing.connection``
    speaks IPv4 only (its TCP sockets are AF_INET), so such an address is refused up front."""
    return ":" in host


def check_address(address, authkey, flag: str = "address") -> tuple:
    """``(host, port)`` checked: an IPv4 address or a host name, a port in 0..65535, and a key for
    any non-loopback host. ``flag`` names the address in the errors (``--listen``, say)."""
    if not (isinstance(address, tuple) and len(address) == 2 and isinstance(address[0], str)
            and isinstance(address[1], int) and 0 <= address[1] <= 65535):
        raise ValueError(f"{flag} must be (host str, port int in 0..65535), got {str(address)[:100]}")
    if is_ipv6(address[0]):
        raise ValueError(f"{flag} {address[0][:100]}:{address[1]}: an IPv6 address, which minihil's transport "
                         f"(multiprocessing.connection, IPv4 only) cannot use; give an IPv4 address or a "
                         f"host name, e.g. {DEFAULT_HOST}:{address[1]}")
    if authkey is None and not is_loopback(address[0]):
        raise ValueError(f"{flag} {address[0][:100]}:{address[1]} is not a loopback address and no key is "
                         f"set: anyone on the network could feed the learner; give a key with "
                         f"--authkey-file or ${AUTHKEY_ENV}, or listen on {DEFAULT_HOST}")
    if authkey is not None and (not isinstance(authkey, bytes) or len(authkey) < MIN_AUTHKEY_BYTES):
        raise ValueError(f"authkey must be bytes of length >= {MIN_AUTHKEY_BYTES}")
    return address



# ----------------------------------------------------------------------------------------------
# Connections with a time limit on every read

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
            try:
                answer_challenge(conn, authkey)   # the order of multiprocessing.connection.Client
            except (BlockingIOError, EOFError):   # SO_RCVTIMEO, or a hang-up: no challenge came
                raise TimeoutError(f"no HMAC challenge from {address[0]}:{address[1]} within {timeout} s: "
                                   f"a learner without a key (give both sides the same key, or neither), "
                                   f"or one too busy to answer") from None
            deliver_challenge(conn, authkey)
    except BaseException:
        conn.close()
        raise
    return conn
