"""The shared-memory link of the SIL plant: one mailbox per direction in a POSIX shm segment.

The plant process is started and found over Zenoh as ever (liveliness token, control queryable,
key expressions of :mod:`plant_sim.sil.wire`); only the per-tick exchange moves here when the
plant runs on the driver's machine. The driver creates the segment (``/dev/shm``, mode 0600: the
plant must run as the same user) and names it in its reset request; the plant maps it, checks the
driver's nonce, and **unlinks the name at once**, so nothing is left behind whichever process
dies. Layout (little endian, 8-byte words; each mailbox on its own 64-byte cache line)::

    line 0  header   magic | version | nonce | plant pid | driver closed | ping | pong | watchdog trips
    line 1  command  seq | epoch | tick | ux (f64) | uy (f64) | plant waits | plant fast | -
    line 2  measure  seq | epoch | tick | wx (f64) | wy (f64) | code | t_sample (f64) | driver waits
    line 3-6 text    the reason of an error reply (code != 0), UTF-8, NUL padded
    line 7+  ring    RING_SLOTS sample slots: seq | epoch | tick | wx (f64) | wy (f64) | t_sample (f64)

The **sample ring** (version 2) keeps every boundary's sample the realtime plant reached, slot
``tick % RING_SLOTS`` (each a seqlock of its own, written before the measurement mailbox): a
plant that was preempted and integrates several periods at once publishes them all, so the loop
catching up closes each tick on its own edge's sample (as the converter of the in-process real
time does) rather than on the newest one again and again. Only the compiled realtime plant
(:mod:`plant_sim.sil.shm_rt`) writes it; a reader that does not find its tick there takes the
mailbox's newest sample, as before.

Each mailbox is a **seqlock** with one writer: the writer makes ``seq`` odd, writes the fields,
makes it even again; a reader takes ``seq``, the fields, ``seq`` again, and keeps the fields only
if both were the same even number (else it reads again). A reader therefore never sees half a
message, and a writer never waits. This relies on stores and loads staying in program order as
seen by the other core: true on x86-64 (total store order), where CPython's element stores
through a ``memoryview`` are plain stores, one C call each (no compiler may merge or reorder
them across calls). On weakly ordered CPUs (ARM) the link is not safe without fences.

A reader spins on ``seq`` for a while (an adaptive budget of passes: halved each time it had to
block, doubled each time the answer came within it, between :data:`MIN_SPIN` and
:data:`SPIN_PASSES` — the adaptive mutex's rule), then, so that two processes sharing
one loaded core do not each spin away a whole time slice before the other runs, sets its
"waits" word, looks once more, and blocks on its **doorbell** (a FIFO next to the segment, also
unlinked once both ends have it); a writer that finds the word set rings it after the write.
A wake-up lost to the store-load reordering x86 allows (the writer's read of "waits" passing
its write of ``seq``) costs at most the wait's timeout (1 ms), never the exchange. On an
isolated core the reader never gets that far: the answer comes within the spin.

A Python loop spinning on ``seq`` re-reads memory every pass (each ``memoryview`` item access is
a load). The compiled ends (:mod:`plant_sim.sil.shm_fast` on the plant's side,
:mod:`scanctl.runtime.kernel_shm` on the driver's) read and write the same words through numpy
views of the segment (:meth:`Segment.arrays`) with the atomic acquire loads and release stores of
:mod:`plant_sim.atomics` (a plain compiled load may be hoisted out of a spin), and leave every
rare case — an error reply, a command out of order, a doorbell to ring or wait on, a timeout — to
the Python code here. Word 6 of the command line counts the commands the plant's compiled loop
answered (:data:`C.FAST`, written by the plant when it returns to Python, and by the realtime loop
of :mod:`plant_sim.sil.shm_rt` every 1024 commands while it runs).
"""

from __future__ import annotations

import mmap
import os
import secrets
import select
from dataclasses import dataclass

import numpy as np

__all__ = ["SHM_DIR", "SHM_MAGIC", "SHM_VERSION", "SEGMENT_BYTES", "TEXT_BYTES", "SPIN_PASSES", "MIN_SPIN",
           "WAIT_S", "RING_SLOTS", "H", "C", "M", "R", "Doorbell", "Segment", "create_segment",
           "attach_segment",
           "shm_available"]

SHM_DIR = "/dev/shm"
SHM_MAGIC = 0x53434E5353484D31  # b"1MHSSNCS": a scanctl shm link segment
SHM_VERSION = 2  # 2: the sample ring
LINE = 8  # words per cache line
TEXT_BYTES = 256
RING_SLOTS = 256  # 5.1 ms of samples at 50 kHz: a plant preempted longer loses the oldest
RING_LINE = 3 + TEXT_BYTES // (LINE * 8)  # the ring's first line
SEGMENT_BYTES = (RING_LINE + RING_SLOTS) * LINE * 8


class H:
    """Word indices of the header line."""

    MAGIC, VERSION, NONCE, PLANT_PID, CLOSED, PING, PONG, WATCHDOG = range(8)


class C:
    """Word indices of the command mailbox (line 1)."""

    SEQ, EPOCH, TICK, UX, UY, WAITS, FAST = (LINE + i for i in range(7))


class M:
    """Word indices of the measurement mailbox (line 2)."""

    SEQ, EPOCH, TICK, WX, WY, CODE, T_SAMPLE, WAITS = (2 * LINE + i for i in range(8))


class R:
    """The sample ring: slot ``k`` (of the plant's tick ``k``) at word ``BASE + (k % RING_SLOTS) *
    LINE``, its words at these offsets."""

    BASE = RING_LINE * LINE
    SEQ, EPOCH, TICK, WX, WY, T_SAMPLE = range(6)


SPIN_PASSES = 2000  # a reader spins at most this many passes (≈ 0.1-0.2 ms of Python), then blocks
MIN_SPIN = 16  # ... and at least this many: the budget halves after a block, doubles after a catch
WAIT_S = 1e-3  # a blocked reader looks again after this long, rung or not


TEXT_OFFSET = 3 * LINE * 8


class Doorbell:
    """A FIFO one end rings and the other waits on (both open it read-write, non-blocking)."""

    def __init__(self, path: str, create: bool):
        if create:
            os.mkfifo(path, 0o600)
        self.fd = os.open(path, os.O_RDWR | os.O_NONBLOCK)

    def ring(self) -> None:
        try:
            os.write(self.fd, b"\0")
        except (BlockingIOError, OSError):  # full (nobody drains it) or closed: nothing to wake
            pass

    def wait(self, timeout_s: float = WAIT_S) -> None:
        """Block until rung or ``timeout_s``; swallow the rings."""
        select.select((self.fd,), (), (), timeout_s)
        try:
            os.read(self.fd, 4096)
        except (BlockingIOError, OSError):
            pass

    def close(self) -> None:
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1


@dataclass
class Segment:
    """A mapped segment: ``q`` (int64 words) and ``d`` (float64 words) view the same memory."""

    name: str
    mm: mmap.mmap
    q: memoryview
    d: memoryview
    owner: bool  # created it (the driver): unlinks it if the plant never did
    cmd_bell: Doorbell | None = None  # rung by the driver, waited on by the plant
    meas_bell: Doorbell | None = None  # rung by the plant, waited on by the driver
    closed: bool = False

    @property
    def path(self) -> str:
        return os.path.join(SHM_DIR, self.name)

    def write_text(self, text: str) -> None:
        raw = text.encode("utf-8")[: TEXT_BYTES - 1]
        self.mm[TEXT_OFFSET:TEXT_OFFSET + TEXT_BYTES] = raw.ljust(TEXT_BYTES, b"\0")

    def read_text(self) -> str:
        raw = bytes(self.mm[TEXT_OFFSET:TEXT_OFFSET + TEXT_BYTES])
        return raw.split(b"\0", 1)[0].decode("utf-8", "replace")

    def arrays(self) -> tuple:
        """``(int64 words, float64 words)``: numpy views of the segment for compiled code (they keep
        the mapping alive: :meth:`close` then leaves the unmapping to the last of them to go)."""
        a = np.frombuffer(self.mm, np.int64, SEGMENT_BYTES // 8)
        return a, a.view(np.float64)

    def unlink(self) -> None:
        """Remove the names (the mappings stay valid). Safe to repeat, and after the plant did it."""
        for p in (self.path, self.path + ".c", self.path + ".m"):
            try:
                os.unlink(p)
            except FileNotFoundError:
                pass

    def open_bells(self, create: bool) -> None:
        self.cmd_bell = Doorbell(self.path + ".c", create)
        self.meas_bell = Doorbell(self.path + ".m", create)

    def close(self) -> None:
        """Unmap (after :meth:`unlink` by the owner). Safe to repeat."""
        if self.closed:
            return
        self.closed = True
        if self.owner:
            self.unlink()
        for b in (self.cmd_bell, self.meas_bell):
            if b is not None:
                b.close()
        for v in (self.q, self.d):
            v.release()
        try:
            self.mm.close()
        except BufferError:  # numpy views (arrays()) still hold it: unmapped when the last one goes
            pass


def shm_available() -> bool:
    """Whether POSIX shared memory is there to map (Linux ``/dev/shm``)."""
    return os.path.isdir(SHM_DIR) and os.access(SHM_DIR, os.W_OK)


def _map(name: str, fd: int, owner: bool) -> Segment:
    try:
        mm = mmap.mmap(fd, SEGMENT_BYTES)
    finally:
        os.close(fd)
    mv = memoryview(mm)
    seg = Segment(name, mm, mv.cast("q"), mv.cast("d"), owner)
    mv.release()
    return seg


def create_segment() -> Segment:
    """The driver's side: a fresh segment (zeroed, mode 0600) with a random nonce in its header."""
    name = f"scanctl-{os.getpid()}-{secrets.token_hex(6)}"
    fd = os.open(os.path.join(SHM_DIR, name), os.O_CREAT | os.O_EXCL | os.O_RDWR, 0o600)
    try:
        os.ftruncate(fd, SEGMENT_BYTES)
    except OSError:
        os.close(fd)
        os.unlink(os.path.join(SHM_DIR, name))
        raise
    seg = _map(name, fd, owner=True)
    try:
        seg.open_bells(create=True)
    except OSError:
        seg.close()
        raise
    q = seg.q
    q[H.VERSION] = SHM_VERSION
    q[H.NONCE] = secrets.randbits(62)
    q[H.MAGIC] = SHM_MAGIC
    return seg


def attach_segment(name: str) -> Segment:
    """The plant's side: map the driver's segment and unlink its name (nothing can leak)."""
    if "/" in name or not name.startswith("scanctl-"):
        raise ValueError(f"not a scanctl shm segment name: {name!r}")
    fd = os.open(os.path.join(SHM_DIR, name), os.O_RDWR)
    if os.fstat(fd).st_size < SEGMENT_BYTES:
        os.close(fd)
        raise ValueError(f"shm segment {name!r} is smaller than {SEGMENT_BYTES} bytes")
    seg = _map(name, fd, owner=False)
    try:
        if seg.q[H.MAGIC] != SHM_MAGIC or seg.q[H.VERSION] != SHM_VERSION:
            raise ValueError(f"shm segment {name!r} is not a version-{SHM_VERSION} scanctl link")
        seg.open_bells(create=False)
    except BaseException:
        seg.close()
        raise
    finally:
        seg.unlink()
    seg.q[H.PLANT_PID] = os.getpid()
    return seg
