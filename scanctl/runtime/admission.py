"""Admission by resources: what a job will cost, known before it is acknowledged or run.

Every job (``scanctl run``, and the daemon at submit) gets a :class:`Cost` from its own numbers
(no planning, no model): the samples of its table, the memory its planning and its run will
hold, the disk its results will take, and a rough planning time. It is checked against the
scanner's ``limits`` section (:class:`scanctl.config.limits.LimitSettings`); a job over a limit
is refused with the numbers (``control.rate_hz: this job needs ≈ 30 GB to run (limit 4 GB)``)
before anything is planned, queued or played.

The cost model is linear in the samples ``N`` of one frame's table (a job's arrays are all of
length ``N``; everything else is a few MB), with coefficients measured by ``bench/admission.py``
(the peak RSS of a fresh process above its start-up, over 2e5-2e6 samples, paper raster,
lockstep ``sim`` backend) and checked against the code's own arrays:

- planning, :data:`PLAN_BYTES_PER_SAMPLE`: the table itself (t, u_ff, w_ref, w_des, u_unc, active,
  line: 81 B/sample) plus the planner's temporaries while it builds it (the half-sample time
  grid, each axis's polynomial evaluation and window kinds, the coupling correction's FFT
  buffers);
- the run, :data:`RUN_BYTES_PER_SAMPLE` on top of the table: the loop's record (t, w_ref, w, u_ff,
  u_fb, u, lateness: 96 B/sample), the tables the loop plays, the metrics' temporaries and the
  copies :func:`scanctl.runtime.results.run_arrays` makes for ``run.npz``; a Rerun recording
  (the daemon's ``daemon.rrd``) adds :data:`RRD_BYTES_PER_SAMPLE`; a job of frames keeps the
  previous frame's record and the learner's tables while the next one runs
  (:data:`FRAME_BYTES_PER_SAMPLE`), and ``learning.mode: ilc`` its law's spectra
  (:data:`ILC_BYTES_PER_SAMPLE`);
- disk, :data:`DISK_BYTES_PER_SAMPLE`: ``table.npz`` + ``run.npz`` (uncompressed npz) + a
  recording, plus a learned table per learning job.

The estimate is the measured slope times :data:`MARGIN` (the allocator's rounding, ``N``
rounded up by a lengthened transition or approach) plus a base (:data:`PLAN_BASE_BYTES`,
:data:`RUN_BASE_BYTES`: the auto-gains design, Rerun's buffers, imports' arrays): the measured
peak is at most the estimate and at least ``(estimate - base) / MARGIN**2``
(``tests/test_service_robust.py`` checks it on a family of job sizes; ``bench/admission.py``
over larger ones). A frame of ``N`` samples is ≈ 0.9 KB/sample to plan and run with a recording.
"""

from __future__ import annotations

import math
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

from plant_sim.schema import ConfigError
from scanctl.config.job import Job
from scanctl.config.limits import LimitSettings

__all__ = ["PLAN_BYTES_PER_SAMPLE", "RUN_BYTES_PER_SAMPLE", "RRD_BYTES_PER_SAMPLE", "DISK_BYTES_PER_SAMPLE",
           "FRAME_BYTES_PER_SAMPLE", "ILC_BYTES_PER_SAMPLE", "MARGIN", "PLAN_BASE_BYTES", "RUN_BASE_BYTES",
           "Cost", "job_samples", "estimate", "available_memory", "free_disk", "check_cost",
           "human_bytes", "check_writable", "DiskHold", "hold_disk", "RESERVE_NAME"]

# measured slopes, bytes per sample of one frame's table (bench/admission.py prints them; the
# numbers in the comments are its peak RSS above start-up, paper raster, 2dof, lockstep sim)
PLAN_BYTES_PER_SAMPLE = 230.0  # 58 MB at 2.0e5 samples, 227 MB at 1.0e6, 453 MB at 2.0e6
RUN_BYTES_PER_SAMPLE = 670.0  # plan + run + results: 254 MB at 2.0e5, 1454 MB at 2.0e6 (when measured;
# since the compiled tick no longer copies its tables, noise and bounds into lists: 158 MB at 2.0e5,
# 311 MB at 6.0e5; the slope is kept, the other kinds' slopes were measured on top of it)
RRD_BYTES_PER_SAMPLE = 530.0  # with a Rerun recording: 335 MB at 2.0e5, 1295 MB at 1.0e6
FRAME_BYTES_PER_SAMPLE = 100.0  # + ILC: 3 frames of ilc 184 MB at 2.0e5, 578 MB at 6.0e5 (985 B/sample)
ILC_BYTES_PER_SAMPLE = 215.0
DISK_BYTES_PER_SAMPLE = 205.0  # table.npz + run.npz + metrics.json: 204 B/sample
RRD_DISK_BYTES_PER_SAMPLE = 155.0  # a recording, per frame: 360 B/sample with it
LEARNED_DISK_BYTES_PER_SAMPLE = 81.0  # learned_table.npz: 286 B/sample for an ilc job
PLAN_S_PER_SAMPLE = 3.0e-6  # rough: 1e6 samples plan in ~3 s on one loaded core
MARGIN = 1.3  # on the slopes; the measured peak lies in [(estimate - BASE) / MARGIN**2, estimate]
PLAN_BASE_BYTES = 32 << 20  # what planning costs whatever the size
RUN_BASE_BYTES = 96 << 20  # what a run costs whatever the size (the auto-gains design, Rerun's buffers)
MEMORY_SHARE = 0.8  # default memory limit: this share of the memory available when checked
DISK_SHARE = 0.95  # default disk limit: this share of the results folder's free space


@dataclass(frozen=True)
class Cost:
    """What one job costs: samples of a frame's table, bytes of memory and disk, seconds to plan."""

    samples: int
    plan_bytes: float
    run_bytes: float
    disk_bytes: float
    plan_s: float

    @property
    def memory_bytes(self) -> float:
        """The larger of the planning and the run peaks (they do not overlap in one process)."""
        return max(self.plan_bytes, self.run_bytes)

    def to_dict(self) -> dict[str, float]:
        return {"samples": self.samples, "plan_bytes": self.plan_bytes, "run_bytes": self.run_bytes,
                "disk_bytes": self.disk_bytes, "plan_s": self.plan_s}


def job_samples(job: Job) -> int:
    """Samples of one frame's table, as the planner makes it with the job's own transition and
    approach: ``ceil((2 T_a + L T_l + 2 T) f_s) + 1`` (:func:`scanctl.planning.raster.build_raster`'s
    duration). A transition the planner lengthens to fit the amplifier adds ``2 ΔT f_s``
    samples, a few per cent of a job; :data:`MARGIN` covers it. A non-raster pattern's is its
    table's (:func:`scanctl.planning.pattern_planner.pattern_samples`)."""
    s, rate = job.scan, job.control.rate_hz
    if not s.is_raster:
        from scanctl.planning.pattern_planner import pattern_samples

        return pattern_samples(job)
    T = s.transition_s
    Ta = s.approach_s if s.approach_s is not None else max(s.line_s, 10 * T)
    return int(math.ceil((2 * Ta + s.lines * s.line_s + 2 * T) * rate - 1e-9)) + 1


def estimate(job: Job, rrd: bool = False) -> Cost:
    """The cost of ``job`` (see the module's docstring for the model and where it comes from).

    Parameters
    ----------
    job : the parsed job.
    rrd : a Rerun recording is made of the run (the daemon's ``daemon.rrd``).
    """
    n = job_samples(job)
    run = RUN_BYTES_PER_SAMPLE + (RRD_BYTES_PER_SAMPLE if rrd else 0.0)
    if job.scan.frames > 1:
        run += FRAME_BYTES_PER_SAMPLE
    if job.learning.mode != "none":
        run += ILC_BYTES_PER_SAMPLE
    disk = DISK_BYTES_PER_SAMPLE + (RRD_DISK_BYTES_PER_SAMPLE * job.scan.frames if rrd else 0.0)
    if job.learning.mode != "none":
        disk += LEARNED_DISK_BYTES_PER_SAMPLE
    return Cost(n, MARGIN * PLAN_BYTES_PER_SAMPLE * n + PLAN_BASE_BYTES, MARGIN * run * n + RUN_BASE_BYTES,
                MARGIN * disk * n + (1 << 20), PLAN_S_PER_SAMPLE * n)


def available_memory() -> float:
    """``MemAvailable`` of ``/proc/meminfo`` (bytes), else the physical memory."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return float(line.split()[1]) * 1024
    except OSError:
        pass
    return float(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))


def free_disk(folder: Path) -> float:
    """Free bytes of the file system ``folder`` is on (its nearest existing parent)."""
    p = Path(folder).resolve()
    while not p.exists():
        p = p.parent
    return float(shutil.disk_usage(p).free)


def human_bytes(n: float) -> str:
    """``30 GB``, ``512 MB``, ``12 kB``: two significant digits, decimal units."""
    for unit, k in (("TB", 1e12), ("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= k:
            return f"{n / k:.2g} {unit}"
    return f"{n:.0f} B"


def _size_field(job: Job) -> str:
    """The field that makes a job big: a line of many samples is the rate's, many lines the lines'
    (a pattern or a path has no lines: its rate's, or its frames')."""
    if not job.scan.is_raster:
        return "scan.frames" if job.scan.frames > 1 else "control.rate_hz"
    if job.scan.frames > 1 and job.scan.frames * job.scan.lines > job.scan.line_s * job.control.rate_hz:
        return "scan.frames"
    return "control.rate_hz" if job.scan.line_s * job.control.rate_hz > job.scan.lines else "scan.lines"


def check_cost(job: Job, cost: Cost, limits: LimitSettings, results: Path | None,
               pending_disk: float = 0.0) -> None:
    """Refuse a job whose memory or disk is over its limit; :class:`ConfigError` with the numbers.

    Parameters
    ----------
    job : the parsed job (names the field that makes it big).
    cost : its :func:`estimate`.
    limits : the scanner's ``limits``.
    results : the folder its results go to (``None``: none, no disk check).
    pending_disk : disk already promised to jobs waiting before it, bytes.
    """
    mem_limit = limits.memory_bytes if limits.memory_bytes is not None else MEMORY_SHARE * available_memory()
    field = _size_field(job)
    for what, need in (("to plan", cost.plan_bytes), ("to run", cost.run_bytes)):
        if need > mem_limit:
            raise ConfigError(field, f"this job needs ≈ {human_bytes(need)} {what} (limit "
                              f"{human_bytes(mem_limit)}{_whence(limits.memory_bytes, 'memory')}): "
                              f"{cost.samples:.3g} samples; ask fewer lines, a lower rate or a shorter line")
    if results is None:
        return
    free = free_disk(results)
    disk_limit = limits.disk_bytes if limits.disk_bytes is not None else DISK_SHARE * free
    disk_limit = min(disk_limit, free)
    if cost.disk_bytes + pending_disk > disk_limit:
        queued = f" besides {human_bytes(pending_disk)} for the jobs before it" if pending_disk else ""
        raise ConfigError(field, f"this job's results need ≈ {human_bytes(cost.disk_bytes)} of disk{queued} "
                          f"(limit {human_bytes(disk_limit)}{_whence(limits.disk_bytes, 'disk')}, "
                          f"{human_bytes(free)} free in {results})")


def _whence(value: float | None, what: str) -> str:
    if value is not None:
        return f", limits.{what}_bytes"
    return ", 80 % of the available memory" if what == "memory" else ", 95 % of the free space"


def check_writable(folder: Path, field: str) -> None:
    """The results folder exists (or is made) and takes a file: :class:`ConfigError` naming ``field``."""
    folder = Path(folder)
    probe = folder / f".write-probe-{os.getpid()}"
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with open(probe, "wb") as fh:
            fh.write(b"0" * 4096)
            fh.flush()
            os.fsync(fh.fileno())
    except OSError as exc:
        raise ConfigError(field, f"cannot write results to {folder}: {exc.strerror or exc}") from exc
    finally:
        try:
            probe.unlink()
        except OSError:
            pass


RESERVE_NAME = ".results-reserve"


@dataclass
class DiskHold:
    """Disk held for a run's results (a preallocated file), given back by :meth:`release`."""

    path: Path | None
    made: Path | None = None  # the folder, when hold_disk made it

    def abandon(self) -> None:
        """Release, and remove the folder again if :func:`hold_disk` made it and it is empty
        (a run refused before its first tick leaves no results folder behind)."""
        self.release()
        if self.made is not None:
            try:
                self.made.rmdir()
            except OSError:  # not empty (something was written), or gone
                pass
            self.made = None

    def release(self) -> None:
        """Free the held space (again: nothing)."""
        if self.path is not None:
            path, self.path = self.path, None
            try:
                path.unlink(missing_ok=True)
            except OSError:  # the folder went read-only: nothing can be written there anyway
                pass


def hold_disk(folder: Path, nbytes: float, field: str) -> DiskHold:
    """Check that ``folder`` takes files and hold ``nbytes`` there (``posix_fallocate``) until
    the results are written: a disk that other writers fill during the run cannot take the
    results' space. :class:`ConfigError` naming ``field`` when it cannot, before any voltage.

    Parameters
    ----------
    folder : the results folder (made if missing).
    nbytes : the results' estimated size (:attr:`Cost.disk_bytes`).
    field : the field a folder that cannot hold them is charged to.
    """
    made = None if Path(folder).exists() else Path(folder)
    check_writable(folder, field)
    path = Path(folder) / RESERVE_NAME
    try:
        fd = os.open(path, os.O_CREAT | os.O_WRONLY | os.O_TRUNC, 0o600)
        try:
            os.posix_fallocate(fd, 0, max(int(nbytes), 1))
        finally:
            os.close(fd)
    except OSError as exc:
        path.unlink(missing_ok=True)
        DiskHold(None, made).abandon()
        raise ConfigError(field, f"{folder} cannot hold this job's results: ≈ {human_bytes(nbytes)} needed, "
                          f"{human_bytes(free_disk(folder))} free ({exc.strerror or exc})") from exc
    return DiskHold(path, made)
