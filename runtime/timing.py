"""Per-tick timing statistics: preallocated, written by the control thread, read by the slow side."""
from __future__ import annotations

import numpy as np

_CAP = 1 << 20  # ~5.8 h at 50 Hz
LATE_WAKE_MS = 0.5  # a wake later than this is explained in the summary (what it waited for)
_LATE_CAP = 1 << 14


class TickStats:
    def __init__(self, capacity: int = _CAP):
        # lateness, observe, infer, send (s), sensor->command, joint-state age, IMU age (ms), then the tick's
        # whole work (wake to the recorder's record), its time on a CPU and waiting for one (ms,
        # runtime.sched_stats); float32 halves the memory (40 MB) and keeps microseconds
        self._a = np.full((capacity, 10), np.nan, dtype=np.float32)
        self._late = np.full((_LATE_CAP, 2), np.nan, dtype=np.float32)  # late wakes: lateness, run-queue wait (ms)
        self.late_wakes = 0
        self.late_wake_threads: dict[str, list[float]] = {}  # name -> [late wakes it ran in, ms it ran]
        self.n = 0
        self.overruns = 0
        self.max_overrun_ms = 0.0

    def tick(self, lateness: float, observe: float, infer: float, send: float, s2c_ms: float | None,
             joint_age_ms: float | None = None, imu_age_ms: float | None = None) -> None:
        i = self.n % len(self._a)
        nan = np.nan
        self._a[i] = (lateness, observe, infer, send, nan if s2c_ms is None else s2c_ms,
                      nan if joint_age_ms is None else joint_age_ms, nan if imu_age_ms is None else imu_age_ms,
                      nan, nan, nan)  # the work's split comes after the tick (work_split)
        self.n += 1

    def work_split(self, wall_ms: float, on_cpu_ms: float, runnable_ms: float) -> None:
        """The last tick's work: wall time, on a CPU and waiting for one (the rest of it, it slept)."""
        if self.n:
            self._a[(self.n - 1) % len(self._a), 7:10] = (wall_ms, on_cpu_ms, runnable_ms)

    def late_wake(self, lateness_ms: float, runnable_ms: float) -> None:
        """A wake over ``LATE_WAKE_MS`` late and how much of it the thread was runnable (waiting for a core)."""
        self._late[self.late_wakes % _LATE_CAP] = (lateness_ms, runnable_ms)
        self.late_wakes += 1

    def late_wake_thread(self, name: str, ran_ms: float) -> None:
        """A thread that ran before a late wake (``RuntimeConfig.trace_late_wakes``)."""
        row = self.late_wake_threads.setdefault(name, [0, 0.0])
        row[0] += 1
        row[1] += ran_ms

    def lateness_causes(self) -> dict:
        """What the late wakes waited for: a core (run-queue time) or something else (the GIL, the timer)."""
        rows = self._late[:min(self.late_wakes, _LATE_CAP)]
        rows = rows[np.isfinite(rows).all(axis=1)]
        late, runq = rows[:, 0], np.minimum(rows[:, 1], rows[:, 0])
        total = float(late.sum())
        return {"threshold_ms": LATE_WAKE_MS, "count": self.late_wakes,
                "waiting_for_a_cpu_ms": round(float(runq.sum()), 3),
                "waiting_for_the_gil_or_timer_ms": round(total - float(runq.sum()), 3),
                "mostly_cpu": int((runq >= 0.5 * late).sum()), "mostly_gil_or_timer": int((runq < 0.5 * late).sum()),
                "threads_that_ran": {name: {"late_wakes": k, "ran_ms": round(ms, 3)} for name, (k, ms) in
                                     sorted(self.late_wake_threads.items(), key=lambda kv: -kv[1][1])} or None}

    def work_causes(self) -> dict:
        """The tick work's wall time (wake to the recorder's record) split into on a CPU, runnable, and
        blocked (the GIL or I/O): p99 of each over all ticks, and the mean split of the slowest 1 %."""
        n = min(self.n, len(self._a))
        a = self._a[:n]
        wall, cpu, runq = a[:, 7], a[:, 8], a[:, 9]
        ok = np.isfinite(wall) & np.isfinite(cpu) & np.isfinite(runq)
        if not ok.any():
            return {"wall_ms": None}
        wall, cpu, runq = wall[ok], cpu[ok], runq[ok]
        blocked = np.maximum(wall - cpu - runq, 0.0)
        slow = np.argsort(wall)[-max(1, len(wall) // 100):]  # the slowest 1 % of ticks, at least one
        p99 = lambda x: round(float(np.percentile(x, 99)), 4)  # noqa: E731
        mean = lambda x: round(float(x[slow].mean()), 4)  # noqa: E731
        return {"wall_ms": p99(wall), "on_cpu_ms": p99(cpu), "runnable_ms": p99(runq), "blocked_ms": p99(blocked),
                "slowest_1pct_mean_ms": {"wall": mean(wall), "on_cpu": mean(cpu), "runnable": mean(runq),
                                         "blocked": mean(blocked)}}

    def overrun(self, lateness: float) -> None:
        self.overruns += 1
        self.max_overrun_ms = max(self.max_overrun_ms, lateness * 1e3)

    def _col(self, j: int, last: int | None = None) -> np.ndarray:
        n = min(self.n, len(self._a))
        col = self._a[:n, j] if last is None else self._a[max(0, n - last):n, j]
        return col[np.isfinite(col)]

    def lateness_ms(self, last: int | None = None) -> np.ndarray:
        return self._col(0, last) * 1e3

    def recent_input_age_max_ms(self, last: int = 100) -> dict[str, float | None]:
        """The oldest joint-state and IMU sample a tick used over the last ``last`` ticks (status)."""
        out = {}
        for name, j in (("joint_state", 5), ("imu", 6)):
            col = self._col(j, last)
            out[name] = round(float(col.max()), 3) if len(col) else None
        return out

    def summary(self) -> dict:
        def pct(x: np.ndarray, scale: float = 1.0) -> dict:
            if len(x) == 0:
                return {"p50": None, "p99": None, "max": None}
            return {"p50": round(float(np.percentile(x, 50)) * scale, 4), "p99": round(float(np.percentile(x, 99)) * scale, 4),
                    "max": round(float(x.max()) * scale, 4)}
        late = pct(self._col(0), 1e3)
        if self.overruns:
            late["max"] = max(late["max"] or 0.0, round(self.max_overrun_ms, 4))
        return {"ticks": self.n, "overruns": self.overruns, "lateness_ms": late,
                "observe_ms": pct(self._col(1), 1e3), "inference_ms": pct(self._col(2), 1e3),
                "send_ms": pct(self._col(3), 1e3), "sensor_to_command_ms": pct(self._col(4)),
                "input_age_ms": {"joint_state": pct(self._col(5)), "imu": pct(self._col(6))},
                "late_wakes": self.lateness_causes(), "tick_work": self.work_causes()}

    def histogram_png(self, path: str, simulated: bool = False) -> str:
        """The wake-up lateness histogram; on a simulated clock (lockstep) a note instead, since a tick
        there wakes exactly on time by construction and its lateness measures nothing."""
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        late = self.lateness_ms()
        fig, ax = plt.subplots(figsize=(7, 3.5))
        if simulated:
            ax.text(0.5, 0.5, "simulated clock (lockstep rig): tick lateness is not a measurement\n"
                    "time a run on the wall clock (--rig robot or desktop) for jitter", ha="center", va="center",
                    transform=ax.transAxes)
            ax.set_axis_off()
            ax.set_title(f"control loop: {self.n} ticks on simulated time")
            fig.tight_layout()
            fig.savefig(path, dpi=110)
            plt.close(fig)
            return path
        if len(late):
            ax.hist(late, bins=80, color="#3b6ea8")
            ax.axvline(np.percentile(late, 99), color="#c0392b", ls="--", label=f"p99 {np.percentile(late, 99):.3f} ms")
            ax.legend()
        ax.set_xlabel("tick wake-up lateness [ms]")
        ax.set_ylabel("ticks")
        ax.set_title(f"control loop jitter: {self.n} ticks, {self.overruns} overruns")
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)
        return path
