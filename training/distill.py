"""Stage 1: DAgger distillation of the composite teacher into the student (paper 3.4).

Each round the student acts in the navigation env, mixed with the teacher as DAgger's beta schedule
says (a fraction beta of the envs follows the teacher for the round; beta falls linearly from 1 to 0
over ``teacher_rounds`` rounds), the composite teacher labels every visited state
(``teacher_action``), the labelled tuples join an aggregated dataset, and the student is trained
with MSE on actions over minibatches drawn from that whole dataset (a fixed number of steps per
round, so a round's cost does not grow with the dataset). The student's guidance head is fitted in the
same step, ``guidance_coef`` times the MSE between its (v, omega) and DWA's command for the state
(the ``guidance`` observation group).

Why not rsl_rl's ``Distillation``: it fits the student on the latest rollout only (no aggregation)
and its models take 1-D groups or its own CNN encoders, while ours is the contract's ``StudentNet``
that the exporter scripts. What is added here is the aggregation: ``AggregatedDataset`` is a
fixed-capacity reservoir, so memory stays bounded and the data kept is a uniform sample over every
state visited in every round (older rounds are not discarded wholesale, as a FIFO would).
"""
from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from policy.networks import StudentNet
from training.distributed import Ranks, average_gradients, broadcast_module, check_in_sync

STUDENT_GROUPS = ("proprio", "height_scan", "depth")
LABEL_GROUPS = ("teacher_action", "guidance")


@dataclass
class DAggerConfig:
    rounds: int = 200
    steps_per_round: int = 24  # per env
    teacher_rounds: int = 20  # beta: 1 at round 0, 0 from this round on
    updates_per_round: int = 8  # minibatch steps per round, drawn from the whole aggregated dataset
    batch_size: int = 1024
    learning_rate: float = 5e-4
    guidance_coef: float = 1.0  # weight of the guidance head's (v, omega) MSE beside the action MSE
    buffer_capacity: int = 100_000  # samples (about 3.5 kB each)
    seed: int = 0


class AggregatedDataset:
    """Reservoir of (student observation, teacher action) pairs with a fixed capacity."""

    def __init__(self, capacity: int, shapes: dict[str, tuple[int, ...]], seed: int = 0):
        self.capacity = capacity
        self.data = {k: torch.zeros((capacity, *s)) for k, s in shapes.items()}
        self.size = 0
        self.seen = 0
        self.rng = np.random.default_rng(seed)

    def add(self, batch: dict[str, torch.Tensor]) -> None:
        n = next(iter(batch.values())).shape[0]
        idx = self.seen + np.arange(n)
        free = idx < self.capacity
        slots = np.where(free, idx, self.rng.integers(0, idx + 1))  # reservoir: keep with p = capacity / seen
        keep = slots < self.capacity
        for k, v in batch.items():
            self.data[k][torch.as_tensor(slots[keep])] = v[torch.as_tensor(keep)].float()
        self.seen += n
        self.size = min(self.capacity, self.seen)

    def sample(self, batch_size: int) -> dict[str, torch.Tensor]:
        """A uniform minibatch (without replacement within the batch) from everything kept."""
        sel = torch.as_tensor(self.rng.choice(self.size, size=min(batch_size, self.size), replace=False))
        return {k: v[sel] for k, v in self.data.items()}


def student_forward(student: torch.nn.Module, obs) -> torch.Tensor:
    return student(*(obs[k] for k in STUDENT_GROUPS))


class DAgger:
    """One student, one env with an attached teacher; ``round()`` collects, aggregates and fits."""

    def __init__(self, env, student: StudentNet, cfg: DAggerConfig = DAggerConfig()):
        if env.teacher is None:
            raise ValueError("DAgger needs the env's composite teacher (env.teacher) to label states")
        self.env, self.student, self.cfg = env, student, cfg
        self.optimizer = torch.optim.Adam(student.parameters(), lr=cfg.learning_rate)
        obs = env.get_observations()
        shapes = {k: tuple(obs[k].shape[1:]) for k in (*STUDENT_GROUPS, *LABEL_GROUPS)}
        self.dataset = AggregatedDataset(cfg.buffer_capacity, shapes, cfg.seed)
        self.round_index = 0
        self.update_times: list[float] = []
        broadcast_module(student)  # under torchrun: every rank starts from rank 0's student

    def round(self) -> dict[str, float | None]:
        """One DAgger round; ``success``/``collision`` are the rates of the episodes that ended in it
        (None when none did: short rounds often end none)."""
        env, cfg = self.env, self.cfg
        beta = max(0.0, 1.0 - self.round_index / max(1, cfg.teacher_rounds))
        teacher_envs = torch.as_tensor(self.dataset.rng.random(env.num_envs) < beta)[:, None]
        obs = env.get_observations()
        stats = {"success": [], "collision": []}
        self.student.eval()
        for _ in range(cfg.steps_per_round):
            self.dataset.add({k: obs[k] for k in (*STUDENT_GROUPS, *LABEL_GROUPS)})
            with torch.inference_mode():
                action = torch.where(teacher_envs, obs["teacher_action"], student_forward(self.student, obs))
            obs, _, _, extras = env.step(action)
            log = extras.get("log", {})
            for k, key in (("success", "Nav/success"), ("collision", "Nav/collision")):
                if key in log:
                    stats[k].append(log[key])
        loss, guidance_loss = self._fit()
        self.round_index += 1
        return {"loss": loss, "guidance_loss": guidance_loss, "beta": beta, "dataset": float(self.dataset.size),
                **{k: float(np.mean(v)) if v else None for k, v in stats.items()}}

    def _fit(self) -> tuple[float, float]:
        """Action MSE and guidance MSE, each averaged over the round's minibatch steps."""
        self.student.train()
        losses, guidance_losses = [], []
        t0 = time.perf_counter()
        for _ in range(self.cfg.updates_per_round):
            batch = self.dataset.sample(self.cfg.batch_size)
            action, guidance = self.student.act_and_guide(*(batch[k] for k in STUDENT_GROUPS))
            action_loss = torch.nn.functional.mse_loss(action, batch["teacher_action"])
            guidance_loss = torch.nn.functional.mse_loss(guidance, batch["guidance"])
            self.optimizer.zero_grad()
            (action_loss + self.cfg.guidance_coef * guidance_loss).backward()
            average_gradients(self.student)  # under torchrun: each rank's reservoir, one averaged step
            self.optimizer.step()
            losses.append(action_loss.item())
            guidance_losses.append(guidance_loss.item())
        self.update_times.append((time.perf_counter() - t0) / max(1, len(losses)))
        return (float(np.mean(losses)), float(np.mean(guidance_losses))) if losses else (float("nan"), float("nan"))

    def state_dict(self) -> dict:
        return {"student": self.student.state_dict(), "optimizer": self.optimizer.state_dict(),
                "round": self.round_index, "config": asdict(self.cfg)}

    def load_state_dict(self, state: dict) -> None:
        self.student.load_state_dict(state["student"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.round_index = int(state["round"])
        broadcast_module(self.student)


def atomic_torch_save(obj, path: Path) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def run_dagger(dagger: DAgger, out: Path, rounds: int, checkpoint_every: int = 5) -> Path:
    """Run until ``rounds`` total rounds, checkpointing atomically (the dataset restarts on resume).
    Under torchrun every rank runs its rounds and rank 0 alone writes."""
    ranks = Ranks.from_env()
    out.mkdir(parents=True, exist_ok=True)
    ckpt = out / "stage1.pt"
    history = []
    bar = tqdm(total=rounds, initial=min(dagger.round_index, rounds), desc="stage1[dagger]", unit="round",
               disable=not ranks.is_main)
    while dagger.round_index < rounds:
        stats = dagger.round()
        check_in_sync({"student": dagger.student})
        history.append({"round": dagger.round_index, **stats})
        bar.update(1)
        bar.set_postfix_str(f"loss {stats['loss']:.4f} guidance {stats['guidance_loss']:.4f} "
                            f"success {'-' if stats['success'] is None else format(stats['success'], '.2f')} "
                            f"data {int(stats['dataset'])}")
        if ranks.is_main and (dagger.round_index % checkpoint_every == 0 or dagger.round_index == rounds):
            atomic_torch_save(dagger.state_dict(), ckpt)
            with open(out / "stage1_log.jsonl", "a") as f:
                for h in history:
                    f.write(json.dumps(h) + "\n")
            history.clear()
    bar.close()
    return ckpt
