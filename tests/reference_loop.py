"""A frozen copy of the control loop's tick as it was before it was compiled: the reference the
compiled tick (scanctl.runtime.kernel) is compared against in tests/test_kernel.py.

Verbatim (but for names) from the last Python implementation: ``ControlLoop._cycle``, the
``AxisController`` of scanctl/feedback/laws.py (numpy products), the ``ModalPlant`` step of
plant_sim/chain.py, ``Supervisor.tick`` and the Python play operators (``PlayStack``). Nothing in
the product uses it: the product has one control law, the compiled one.
"""

from __future__ import annotations

import time

import numpy as np

from drivers.base import DriverError, DriverLimit
from plant_sim.hysteresis import PlayStack
from scanctl.config.controller import ControllerSettings
from scanctl.feedback.laws import controller_ss
from scanctl.runtime.loop import ControlLoop, RunOutcome, State, _Overrun
from scanctl.runtime.supervisor import Supervised, Supervisor


class RefAxisController:
    def __init__(self, s: ControllerSettings, Ts: float):
        A, B, C, D = controller_ss(s, Ts)
        self.kp, self.ki_ts = s.kp, s.ki * Ts
        self.antiwindup = s.antiwindup
        r = slice(1, A.shape[0])  # all but the integrator (state 0, which feeds y with C[0] = 1)
        n = A.shape[0] - 1
        self.M = np.block([[A[r, r], B[r, None]], [C[None, r], np.array([[D - self.ki_ts]])]])
        self.n = n
        self._buf = (np.zeros(n + 1), np.zeros(n + 1))
        self._mv = tuple(memoryview(b) for b in self._buf)
        self.reset()

    def reset(self) -> None:
        self.integ = 0.0
        for b in self._buf:
            b[:] = 0.0
        self._cur = 0
        self.pending = 0.0

    def update(self, e: float, saturated_sign: float) -> float:
        out = self.pending
        # anti-windup: do not integrate further into the saturation the last output hit
        if not (self.antiwindup and saturated_sign * e > 0):
            self.integ += self.ki_ts * e
        cur, nxt = self._cur, 1 - self._cur
        self._mv[cur][self.n] = e
        np.dot(self.M, self._buf[cur], out=self._buf[nxt])
        self._cur = nxt
        self.pending = self._mv[nxt][self.n] + self.integ
        return out


class RefModalPlant:
    """The old ModalPlant's product (dense numpy) on a ModalPlant's matrix, same interface."""

    def __init__(self, plant):
        self.M, self.n2 = plant.M, plant.n2
        self._buf = (np.zeros(self.n2 + 2), np.zeros(self.n2 + 2))
        self._mv = tuple(memoryview(b) for b in self._buf)
        self.reset()

    def reset(self) -> None:
        for b in self._buf:
            b[:] = 0.0
        self._cur = 0
        self.wx = self.wy = 0.0

    def step(self, ux: float, uy: float) -> None:
        cur, nxt = self._cur, 1 - self._cur
        mv = self._mv[cur]
        mv[self.n2], mv[self.n2 + 1] = ux, uy
        np.dot(self.M, self._buf[cur], out=self._buf[nxt])
        out = self._mv[nxt]
        self.wx, self.wy = out[self.n2], out[self.n2 + 1]
        self._cur = nxt


class RefSupervisor(Supervisor):
    """The Python supervisor tick, on its own attributes."""

    def reset(self) -> None:
        super().reset()
        self._band2, self._peak = self.band2.tolist(), self.peak.tolist()  # the bounds as the tick read them
        self.sx1 = self.sx2 = self.sy1 = self.sy2 = 0.0  # the high-passes' states
        self.mx = self.my = 0.0  # running mean squares
        self.px = self.py = 0  # ticks in a row beyond the peak bound
        self.cx = self.cy = 0.0  # running clamped ticks

    def tick(self, n: int, wx: float, wy: float, bx: float, by: float, cx: bool, cy: bool) -> None:
        """Check tick ``n``: the readings, the feedback command applied, whether each axis was clamped.
        Raises :class:`Supervised` when a rule fires."""
        if wx >= self.fs[0] or wx <= -self.fs[0] or wy >= self.fs[1] or wy <= -self.fs[1]:
            self._over_range(n, wx, wy)
        if not self.feedback:
            return
        # the band: u_fb through the high-pass (transposed direct form II), its running mean square
        yx = self.b0 * bx + self.sx1
        self.sx1 = self.b1 * bx - self.a1 * yx + self.sx2
        self.sx2 = self.b2 * bx - self.a2 * yx
        yy = self.b0 * by + self.sy1
        self.sy1 = self.b1 * by - self.a1 * yy + self.sy2
        self.sy2 = self.b2 * by - self.a2 * yy
        aw = self.aw
        self.mx = aw * self.mx + (1.0 - aw) * yx * yx
        self.my = aw * self.my + (1.0 - aw) * yy * yy
        i = n if n < self._n else self._n - 1
        b2 = self._band2[i]
        if self.mx > b2[0]:
            self._oscillation(n, 0)
        if self.my > b2[1]:
            self._oscillation(n, 1)
        pk = self._peak[i]
        self.px = self.px + 1 if (bx > pk[0] or -bx > pk[0]) else 0
        self.py = self.py + 1 if (by > pk[1] or -by > pk[1]) else 0
        if self.px >= self.peak_ticks:
            self._peak_out(n, 0, bx)
        if self.py >= self.peak_ticks:
            self._peak_out(n, 1, by)
        self.cx = self.ac * self.cx + (1.0 if cx else 0.0)
        self.cy = self.ac * self.cy + (1.0 if cy else 0.0)
        if self.cx > self.clamp_limit:
            self._clamping(n, 0)
        if self.cy > self.clamp_limit:
            self._clamping(n, 1)


class RefLoop(ControlLoop):
    """ControlLoop with the old Python tick, the old controllers and (for a SimDriver) the old
    plant product."""

    def arm(self) -> None:
        super().arm()
        self._uff, self._ref = self.u_ff.tolist(), self.w_ref.tolist()  # as the Python tick read them
        self.cx = RefAxisController(self.controller, self.Ts) if self.feedback else None
        self.cy = RefAxisController(self.controller, self.Ts) if self.feedback else None
        chain = getattr(self.driver, "chain", None)
        if chain is not None:
            chain.plant = RefModalPlant(chain.plant)
            h = chain.model.hysteresis
            if h is not None:  # the Python play operators
                chain.hyst = tuple(PlayStack(h.thresholds_v[a], h.weights[a]) for a in range(2))

    def _cycle(self, progress) -> RunOutcome:
        drv, rec, Ts = self.driver, self.rec, self.Ts
        N = len(self._uff)
        uff, ref = self._uff, self._ref
        cx, cy = self.cx, self.cy
        fb = self.feedback
        fbx, fby = self.axes
        realtime = self.settings.clock == "realtime"
        spin = self.settings.spin_s
        policy_fault = self.settings.overrun_policy == "fault"
        max_total, max_run = self.settings.max_overruns, self.settings.max_consecutive_overruns
        cancel = self.cancel_event
        sup = self.supervisor
        supervised = None
        # flat memoryviews: storing a Python float through them costs a third of ndarray[n, i]
        r_t, r_late = memoryview(rec.t), memoryview(rec.lateness)
        r_ref, r_w, r_ff, r_fb, r_u = (memoryview(a.reshape(-1))
                                       for a in (rec.w_ref, rec.w, rec.u_ff, rec.u_fb, rec.u))
        step_progress = max(1, N // 20)
        sat_x = sat_y = 0.0
        overruns = run = 0
        reason, error, driver_lost = "done", None, False
        n = 0
        perf, sleep = time.perf_counter, time.sleep
        t0 = self._t0 = perf()
        try:
            while n < N:
                if realtime:
                    deadline = t0 + n * Ts
                    now = perf()
                    if deadline - now > spin:
                        sleep(deadline - now - spin)
                    while perf() < deadline:
                        pass
                    late = perf() - deadline
                    if late > Ts:
                        overruns += 1
                        run += 1
                        if policy_fault and (overruns > max_total or run > max_run):
                            raise _Overrun(overruns, run, late)
                    else:
                        run = 0
                    r_late[n] = late
                # read
                wx, wy = drv.read(n)
                # update
                rx, ry = ref[n]
                fx, fy = uff[n]
                if fb:
                    bx = cx.update(rx - wx, sat_x) if fbx else 0.0
                    by = cy.update(ry - wy, sat_y) if fby else 0.0
                else:
                    bx = by = 0.0
                ux, uy = fx + bx, fy + by
                # write
                sx, sy = drv.write(n, ux, uy)
                sat_x = 0.0 if sx == ux else (1.0 if ux > sx else -1.0)
                sat_y = 0.0 if sy == uy else (1.0 if uy > sy else -1.0)
                # record
                r_t[n] = n * Ts
                k = 2 * n
                r_ref[k], r_ref[k + 1] = rx, ry
                r_w[k], r_w[k + 1] = wx, wy
                r_ff[k], r_ff[k + 1] = fx, fy
                r_fb[k], r_fb[k + 1] = bx, by
                r_u[k], r_u[k + 1] = sx, sy
                n += 1
                rec.n = n
                if sup is not None:  # raises Supervised: stopped, the tick recorded
                    sup.tick(n - 1, wx, wy, bx, by, sx != ux, sy != uy)
                if cancel.is_set():
                    reason = "interrupted" if self.interrupted else "cancelled"
                    break
                if progress is not None and n % step_progress == 0:
                    progress(n, N)
        except KeyboardInterrupt:
            reason = "interrupted"
        except Supervised as exc:  # not the loop its design predicted: stopped, faulted, ramped
            reason, error = "fault", str(exc)
            supervised = {"rule": exc.rule, "axis": exc.axis, "tick": exc.tick, "message": str(exc)}
        except _Overrun as exc:  # the loop cannot keep its period: the loop check no longer holds
            reason, error = "fault", str(exc)
        except DriverLimit as exc:  # a non-finite command: the driver refused it, and is fine
            reason, error = "fault", str(exc)
        except DriverError as exc:  # the backend is lost or faulted
            reason, error, driver_lost = "fault", str(exc), True
        elapsed = perf() - t0
        ticks = n
        self.ramp_ticks = self._ramp_down(n, driver_lost)
        self.state = State.FAULTED if error else State.STOPPED
        return RunOutcome(self.state, reason, ticks, elapsed, overruns, self.driver.clamps, error,
                          supervisor=supervised)
