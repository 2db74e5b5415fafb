"""AMP: one feature function for env and data, a discriminator that tells the reference from other
motion, and AMPPPO training, saving and loading through rsl_rl's own OnPolicyRunner."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from rsl_rl.env import VecEnv
from rsl_rl.runners import OnPolicyRunner
from tensordict import TensorDict

from drivers.robot import ROBOT
from training.amp import (AMP_FEATURE_DIM, AMPPPO, DEFAULT_DATA_PATH, Discriminator, amp_features,
                          default_amp_cfg, load_expert_transitions)
from training.reference_gait import ReferenceGait

torch.set_num_threads(1)
DEFAULT = torch.tensor(ROBOT.default_q[:26], dtype=torch.float32)
HEIGHT = ReferenceGait().standing_height


class RandomMotionEnv(VecEnv):
    """Joint positions relax towards the actions plus noise; random episode ends; 'amp' group."""

    def __init__(self, num_envs: int = 8, max_episode_length: int = 12, seed: int = 0) -> None:
        self.num_envs, self.num_actions, self.max_episode_length = num_envs, 26, max_episode_length
        self.device, self.cfg = "cpu", {}
        self.episode_length_buf = torch.zeros(num_envs, dtype=torch.long)
        self.gen = torch.Generator().manual_seed(seed)
        self.q = DEFAULT.repeat(num_envs, 1)
        self.qd = torch.zeros(num_envs, 26)

    def _noise(self, *shape: int) -> torch.Tensor:
        return torch.randn(*shape, generator=self.gen)

    def get_observations(self) -> TensorDict:
        n = self.num_envs
        amp = amp_features(self.q, self.qd, 0.3 * self._noise(n, 3), 0.3 * self._noise(n, 3),
                           HEIGHT + 0.02 * self._noise(n, 1))
        return TensorDict({"policy": torch.cat([self.q - DEFAULT, 0.1 * self.qd], -1), "amp": amp}, batch_size=[n])

    def step(self, actions: torch.Tensor) -> tuple[TensorDict, torch.Tensor, torch.Tensor, dict]:
        q_new = self.q + 0.2 * (DEFAULT + 0.3 * actions.clamp(-1, 1) - self.q) + 0.01 * self._noise(*self.q.shape)
        self.qd, self.q = (q_new - self.q) / 0.02, q_new
        self.episode_length_buf += 1
        time_outs = self.episode_length_buf >= self.max_episode_length
        dones = time_outs | (torch.rand(self.num_envs, generator=self.gen) < 0.05)
        rewards = -(self.q - DEFAULT).square().mean(-1)
        self.q[dones], self.qd[dones], self.episode_length_buf[dones] = DEFAULT, 0.0, 0
        return self.get_observations(), rewards, dones.long(), {"time_outs": time_outs, "log": {}}


def _train_cfg(**amp_cfg) -> dict:
    amp_cfg = {**default_amp_cfg(), "disc_hidden_dims": [64, 64], "batch_size": 64, "replay_buffer_size": 500,
               **amp_cfg}
    return {
        "num_steps_per_env": 8, "save_interval": 100, "obs_groups": {"actor": ["policy"], "critic": ["policy"]},
        "actor": {"class_name": "MLPModel", "hidden_dims": [32, 32], "activation": "elu",
                  "distribution_cfg": {"class_name": "GaussianDistribution", "init_std": 0.5}},
        "critic": {"class_name": "MLPModel", "hidden_dims": [32, 32], "activation": "elu"},
        "algorithm": {"class_name": "training.amp:AMPPPO", "num_learning_epochs": 2, "num_mini_batches": 2,
                      "learning_rate": 1e-3, "amp_cfg": amp_cfg},
    }


def test_features_agree_between_numpy_and_torch_and_vanish_when_standing():
    rng = np.random.default_rng(0)
    parts = [rng.normal(size=(5, d)) for d in (26, 26, 3, 3, 1)]
    feats = amp_features(*parts)
    assert feats.shape == (5, AMP_FEATURE_DIM) == (5, 59) and feats.dtype == np.float32
    torch_feats = amp_features(*[torch.from_numpy(p) for p in parts])
    np.testing.assert_allclose(torch_feats.numpy(), feats, rtol=1e-6)
    standing = amp_features(ROBOT.default_q[None, :26], np.zeros((1, 26)), np.zeros((1, 3)), np.zeros((1, 3)),
                            np.array([[HEIGHT]]))
    np.testing.assert_allclose(standing, 0.0, atol=1e-6)


def test_expert_transitions_pair_consecutive_frames_of_one_clip():
    expert = load_expert_transitions(DEFAULT_DATA_PATH)
    with np.load(DEFAULT_DATA_PATH) as data:
        frames, clips = len(data["clip"]), len(data["clip_command"])
        first = amp_features(data["joint_pos"][:2], data["joint_vel"][:2], data["base_lin_vel"][:2],
                             data["base_ang_vel"][:2], data["base_height"][:2])
    assert expert.shape == (frames - clips, 2 * AMP_FEATURE_DIM)
    np.testing.assert_allclose(expert[0].numpy(), np.concatenate([first[0], first[1]]), rtol=1e-6)


def _random_motion_transitions(n: int, gen: torch.Generator) -> torch.Tensor:
    """Smooth random joint motion around the default pose with consistent velocities."""
    q0 = DEFAULT + 0.3 * torch.randn(n, 26, generator=gen)
    qd = 1.5 * torch.randn(n, 26, generator=gen)
    q1 = q0 + 0.02 * qd
    lin, ang = 0.4 * torch.randn(n, 3, generator=gen), 0.4 * torch.randn(n, 3, generator=gen)
    h = HEIGHT + 0.03 * torch.randn(n, 1, generator=gen)
    return torch.cat([amp_features(q0, qd, lin, ang, h), amp_features(q1, qd, lin, ang, h)], -1)


def test_discriminator_separates_reference_from_random_motion():
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(1)
    expert = load_expert_transitions(DEFAULT_DATA_PATH)
    disc = Discriminator(AMP_FEATURE_DIM)  # the default [512, 256]
    opt = torch.optim.Adam(disc.parameters(), lr=1e-3)
    for _ in range(300):
        batch = expert[torch.randint(0, len(expert), (128,))]
        loss, _ = disc.loss(batch, _random_motion_transitions(128, gen), grad_penalty=10.0)
        opt.zero_grad()
        loss.backward()
        opt.step()
    _, stats = disc.loss(expert[:2000], _random_motion_transitions(2000, gen), grad_penalty=0.0)
    assert stats["amp_expert_score"] > 0.3 > -0.3 > stats["amp_policy_score"], stats  # targets +1 / -1
    style_expert = disc.style_reward(expert[:2000], coef=1.0).mean()
    style_random = disc.style_reward(_random_motion_transitions(2000, gen), coef=1.0).mean()
    assert style_expert > style_random + 0.2, (style_expert, style_random)


def test_style_reward_is_mixed_in_and_dones_get_none():
    torch.manual_seed(0)
    env = RandomMotionEnv()
    runner = OnPolicyRunner(env, _train_cfg(task_reward_lerp=0.0, style_reward_coef=2.0), log_dir=None)
    alg: AMPPPO = runner.alg
    obs = env.get_observations()
    terminated = []
    with torch.inference_mode():
        for _ in range(4):
            obs, rewards, dones, extras = env.step(alg.act(obs))
            alg.process_env_step(obs, rewards, dones, extras)
            terminated.append(dones.bool() & ~extras["time_outs"])  # timeouts get a bootstrap on top
    stored = alg.storage.rewards[:4, :, 0]
    done = alg.storage.dones[:4, :, 0].bool()
    terminated = torch.stack(terminated)
    assert terminated.any() and torch.all(stored[terminated] == 0.0)
    live = stored[~done]
    assert torch.all(live >= 0.0) and torch.all(live <= 2.0) and live.std() > 0.0
    assert alg.replay.size == int((~done).sum())


def test_amp_ppo_trains_saves_and_loads_through_on_policy_runner(tmp_path):
    torch.manual_seed(0)
    env = RandomMotionEnv()
    runner = OnPolicyRunner(env, _train_cfg(), log_dir=None)
    alg: AMPPPO = runner.alg
    assert isinstance(alg, AMPPPO) and alg.discriminator.net[0].in_features == 2 * AMP_FEATURE_DIM
    before = [p.detach().clone() for p in alg.discriminator.parameters()]
    runner.learn(2)
    assert any(not torch.equal(a, b) for a, b in zip(before, alg.discriminator.parameters()))
    assert alg.replay.size > 0

    # one more iteration by hand to read the loss dict the runner logs
    obs = env.get_observations()
    with torch.inference_mode():
        for _ in range(runner.cfg["num_steps_per_env"]):
            obs, rewards, dones, extras = env.step(alg.act(obs))
            alg.process_env_step(obs, rewards, dones, extras)
        alg.compute_returns(obs)
    losses = alg.update()
    for key in ("value", "surrogate", "amp_discriminator", "amp_grad_penalty", "amp_expert_score",
                "amp_policy_score", "amp_style_reward"):
        assert np.isfinite(losses[key]), key
    assert 0.0 <= losses["amp_style_reward"] <= alg.amp_cfg.style_reward_coef

    path = tmp_path / "model.pt"
    runner.save(str(path))
    other = OnPolicyRunner(RandomMotionEnv(seed=1), _train_cfg(), log_dir=None)
    other.load(str(path))
    for a, b in zip(alg.discriminator.state_dict().values(), other.alg.discriminator.state_dict().values()):
        assert torch.equal(a, b)
    for a, b in zip(alg.actor.state_dict().values(), other.alg.actor.state_dict().values()):
        assert torch.equal(a, b)
    assert other.alg.disc_optimizer.state_dict()["state"]  # Adam moments came along


def test_env_without_amp_group_is_rejected():
    class NoAmp(RandomMotionEnv):
        def get_observations(self) -> TensorDict:
            obs = super().get_observations()
            del obs["amp"]
            return obs

    with pytest.raises(KeyError, match="amp"):
        OnPolicyRunner(NoAmp(), _train_cfg(), log_dir=None)


def _toy_mirror(env, obs: TensorDict | None, actions: torch.Tensor | None):
    """A sagittal-mirror stand-in (any involution serves): policy rows reversed and negated."""
    out_obs = out_act = None
    if obs is not None:
        mirrored = obs.clone()
        mirrored["policy"] = -obs["policy"].flip(-1)
        out_obs = torch.cat([obs, mirrored], dim=0)
    if actions is not None:
        out_act = torch.cat([actions, -actions.flip(-1)], dim=0)
    return out_obs, out_act


def _one_update_with(symmetry_class: type | None) -> tuple[list[torch.Tensor], dict, int]:
    """The actor after one PPO+AMP update with the mirror loss, and the rows the actor's MLP saw."""
    torch.manual_seed(0)
    cfg = _train_cfg()
    cfg["algorithm"]["symmetry_cfg"] = {"data_augmentation_func": _toy_mirror, "use_data_augmentation": False,
                                        "use_mirror_loss": True, "mirror_loss_coeff": 0.5}
    env = RandomMotionEnv()
    alg: AMPPPO = OnPolicyRunner(env, cfg, log_dir=None).alg
    if symmetry_class is not None:  # rsl_rl's own extension, as PPO builds it from symmetry_cfg
        alg.symmetry = symmetry_class(**cfg["algorithm"]["symmetry_cfg"], env=env)
    obs = env.get_observations()
    with torch.inference_mode():
        for _ in range(8):
            obs, rewards, dones, extras = env.step(alg.act(obs))
            alg.process_env_step(obs, rewards, dones, extras)
        alg.compute_returns(obs)
    rows = [0]
    hook = alg.actor.mlp.register_forward_hook(lambda _m, inputs, _out: rows.__setitem__(0, rows[0] + len(inputs[0])))
    torch.manual_seed(1)  # the same mini-batches for both
    losses = alg.update()
    hook.remove()
    return [p.detach().clone() for p in alg.actor.parameters()], losses, rows[0]


def test_mirror_loss_reuses_ppos_forward_with_rsl_rls_result():
    from rsl_rl.extensions import Symmetry
    from training.mirror_loss import MirrorLossFromPPOForward

    fused, fused_losses, fused_rows = _one_update_with(None)
    reference, reference_losses, reference_rows = _one_update_with(Symmetry)
    assert reference_losses["symmetry"] > 0.0
    assert fused_losses["symmetry"] == pytest.approx(reference_losses["symmetry"], rel=1e-5)
    for a, b in zip(fused, reference):
        assert torch.allclose(a, b, atol=1e-6), (a - b).abs().max()
    # PPO's pass plus the mirrored half, against PPO's pass plus both halves again: 2/3 of the rows
    assert 3 * fused_rows == 2 * reference_rows
    assert isinstance(OnPolicyRunner(RandomMotionEnv(), {**_train_cfg(), "algorithm": {
        **_train_cfg()["algorithm"], "symmetry_cfg": {"data_augmentation_func": _toy_mirror, "use_mirror_loss": True,
                                                      "mirror_loss_coeff": 0.5}}}, log_dir=None).alg.symmetry,
                      MirrorLossFromPPOForward)


def test_mirror_loss_refuses_a_batch_the_actor_has_not_just_seen():
    from types import SimpleNamespace

    from training.mirror_loss import MirrorLossFromPPOForward

    env = RandomMotionEnv()
    loss = MirrorLossFromPPOForward(env, _toy_mirror, use_mirror_loss=True, mirror_loss_coeff=0.5)
    alg: AMPPPO = OnPolicyRunner(env, _train_cfg(), log_dir=None).alg
    obs = env.get_observations()
    alg.actor(obs[:4], stochastic_output=True)
    with pytest.raises(RuntimeError, match="PPO's forward"):
        loss.compute_loss(alg.actor, SimpleNamespace(observations=obs), len(obs))
