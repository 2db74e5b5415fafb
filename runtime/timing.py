"""Per-tick timing statistics: preallocated, written by the control thread, read by the slow side."""
from __future__ import annotations

import numpy as np

_CAP = 1 << 20  # ~5.8 h at 50 Hz


class TickStats:
    def __init__(self, capacity: int = _CAP):
        # lateness, observe, infer, send (s), sensor->command, joint-state age, IMU age (ms); float32 halves
        # the table's memory (29 MB) and keeps microseconds
        self._a = np.full((capacity, 7), np.nan, dtype=np.float32)
        self.n = 0
        self.overruns = 0
        self.max_overrun_ms = 0.0

    def tick(self, lateness: float, observe: float, infer: float, send: float, s2c_ms: float | None,
             joint_age_ms: float | None = None, imu_age_ms: float | None = None) -> None:
        i = self.n % len(self._a)
        nan = np.nan
        self._a[i] = (lateness, observe, infer, send, nan if s2c_ms is None else s2c_ms,
                      nan if joint_age_ms is None else joint_age_ms, nan if imu_age_ms is None else imu_age_ms)
        self.n += 1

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
                "input_age_ms": {"joint_state": pct(self._col(5)), "imu": pct(self._col(6))}}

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
