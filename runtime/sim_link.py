"""The hardware-in-the-loop side of ``guidewalk-run --sim``: start or connect to the emulator, and the
scenes it runs. The only module of ``runtime`` that touches ``sim_hw``, and only inside functions: the
robot needs no MuJoCo."""
from __future__ import annotations

import logging
import subprocess
import sys
import time
from dataclasses import dataclass

import zenoh

from drivers.zenoh_link import Keys, TlsFiles, free_port, loopback_endpoint, open_session, request

log = logging.getLogger(__name__)


def scene_names() -> tuple[str, ...]:
    from sim_hw.scenes import SCENE_NAMES

    return tuple(SCENE_NAMES)


def scene_params(scene: str, seed: int, text: str | None) -> dict:
    """The scene builder's parameters from ``--scene-params`` JSON (ValueError naming what is wrong)."""
    from sim_hw.scenes import SCENE_NAMES, parse_scene_params

    if scene not in SCENE_NAMES:
        raise ValueError(f"--scene {scene!r}: choose one of {', '.join(SCENE_NAMES)}")
    return parse_scene_params(scene, seed, text)


def build_sim_scene(scene: str, seed: int, params: dict):
    """The emulator's scene as the run asked for it (ground-truth height scan, scoring, the plot)."""
    from sim_hw.scenes import build_scene

    return build_scene(scene, seed=seed, **params)


@dataclass
class SimLink:
    session: zenoh.Session
    keys: Keys
    endpoint: str
    child: subprocess.Popen | None = None

    @property
    def exited(self) -> str | None:
        """How the emulator child ended, or None while it runs (or when it is not ours)."""
        if self.child is None or self.child.poll() is None:
            return None
        return f"the emulator exited with code {self.child.returncode}"

    def control(self, op: str, **kw) -> dict:
        if self.exited:  # no 10 s wait on a child that is gone
            raise RuntimeError(self.exited)
        rep = request(self.session, self.keys.sim_control, {"op": op, **kw}, timeout_s=10.0)
        if not rep.get("ok"):
            raise RuntimeError(f"emulator refused {op}: {rep.get('error')}")
        return rep

    def close(self) -> None:
        self.session.close()
        if self.child is not None and self.child.poll() is None:
            self.child.terminate()
            try:
                self.child.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.child.kill()


def start_emulator(scene: str, seed: int, latency_ms: float, prefix: str, connect: str | None = None,
                   harness: bool = True, wait_s: float = 30.0, extra_args: list[str] | None = None,
                   tls: TlsFiles | None = None) -> SimLink:
    """Spawn ``guidewalk-sim-hw`` as a child on a free loopback port (or connect to ``connect``) and wait for it."""
    child = None
    if connect is None:
        endpoint = loopback_endpoint(free_port())
        args = [sys.executable, "-m", "sim_hw.cli", "--scene", scene, "--seed", str(seed), "--endpoint", endpoint,
                "--prefix", prefix, "--latency-ms", str(latency_ms), "--quiet", "--exit-with-parent", *(extra_args or [])]
        if harness:
            args.append("--harness")
        child = subprocess.Popen(args)
    else:
        endpoint = connect
    session = open_session(connect=[endpoint], tls=tls if connect is not None else None)
    link = SimLink(session, Keys(prefix), endpoint, child)
    deadline = time.monotonic() + wait_s
    while True:
        try:
            link.control("ping")
            return link
        except (TimeoutError, RuntimeError):
            if child is not None and child.poll() is not None:
                link.close()
                raise RuntimeError(f"the emulator exited with code {child.returncode} during start-up") from None
            if time.monotonic() > deadline:
                link.close()
                raise TimeoutError(f"no emulator answered on {endpoint} within {wait_s} s") from None
