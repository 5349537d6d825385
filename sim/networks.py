"""SAC actor and critic networks: the paper's task-decoupled architecture and a plain MLP.

Task-decoupled (paper §3.3): three decoupling sub-networks read the tomato part, the branch
part and the collision part of the observation. Actor: each arm has a head (an integration
network) over its own task features plus the collision features, giving that arm's 6 means and
log-stds. Critic: the action is appended to each part; an integration network over the three
feature vectors gives Q. Both plug into stable-baselines3's SAC through `DecoupledSACPolicy`.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BaseModel
from stable_baselines3.sac.policies import LOG_STD_MAX, LOG_STD_MIN, Actor, SACPolicy
from torch import nn

from controller.observation import get_layout


@dataclass(frozen=True)
class Preset:
    """Layer widths: decoupling sub-networks, actor integration, critic integration."""

    decoupling: int
    actor_integration: int
    critic_integration: int
    mlp_actor: tuple[int, ...]
    mlp_critic: tuple[int, ...]


PRESETS = {
    # the paper's sizes (one update costs ~0.3 s on the 2-core CI machine)
    "paper": Preset(512, 1024, 1536, (1024, 1024), (1536, 1024)),
    # trains here in hours; the MLP widths are chosen for a parameter count close to the decoupled nets
    "cpu": Preset(96, 192, 192, (320, 320), (272, 272)),
}


def _mlp(n_in: int, widths: list[int], act=nn.ReLU) -> nn.Sequential:
    layers: list[nn.Module] = []
    for w in widths:
        layers += [nn.Linear(n_in, w), act()]
        n_in = w
    return nn.Sequential(*layers)


def _register_parts(module: nn.Module, layout_name: str):
    """Give `module` the index buffers idx_t / idx_b / idx_c of the layout's three parts."""
    lay = get_layout(layout_name)
    for name, part in (("idx_t", lay.tomato_part), ("idx_b", lay.branch_part), ("idx_c", lay.collision_part)):
        module.register_buffer(name, th.tensor(part, dtype=th.long), persistent=False)
    return lay


class DecoupledActorNet(nn.Module):
    """Observation → (mean, log_std) of the 12 role-ordered joint actions."""

    def __init__(self, layout_name: str, decoupling: int, integration: int) -> None:
        super().__init__()
        lay = _register_parts(self, layout_name)
        self.f_t = _mlp(len(lay.tomato_part), [decoupling])
        self.f_b = _mlp(len(lay.branch_part), [decoupling])
        self.f_c = _mlp(len(lay.collision_part), [decoupling])
        self.head_t = _mlp(2 * decoupling, [integration, integration // 2])
        self.head_b = _mlp(2 * decoupling, [integration, integration // 2])
        self.mu_t, self.ls_t = nn.Linear(integration // 2, 6), nn.Linear(integration // 2, 6)
        self.mu_b, self.ls_b = nn.Linear(integration // 2, 6), nn.Linear(integration // 2, 6)

    def forward(self, obs: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        ft = self.f_t(obs.index_select(1, self.idx_t))
        fb = self.f_b(obs.index_select(1, self.idx_b))
        fc = self.f_c(obs.index_select(1, self.idx_c))
        ht = self.head_t(th.cat([ft, fc], dim=1))
        hb = self.head_b(th.cat([fb, fc], dim=1))
        mean = th.cat([self.mu_t(ht), self.mu_b(hb)], dim=1)
        log_std = th.cat([self.ls_t(ht), self.ls_b(hb)], dim=1)
        return mean, log_std


class MlpActorNet(nn.Module):
    def __init__(self, n_obs: int, widths: tuple[int, ...]) -> None:
        super().__init__()
        self.body = _mlp(n_obs, list(widths))
        self.mu, self.ls = nn.Linear(widths[-1], 12), nn.Linear(widths[-1], 12)

    def forward(self, obs: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        h = self.body(obs)
        return self.mu(h), self.ls(h)


class DecoupledQNet(nn.Module):
    """(obs, action) → Q with the action appended to each decoupled part."""

    def __init__(self, layout_name: str, decoupling: int, integration: int) -> None:
        super().__init__()
        lay = _register_parts(self, layout_name)
        self.f_t = _mlp(len(lay.tomato_part) + 12, [decoupling])
        self.f_b = _mlp(len(lay.branch_part) + 12, [decoupling])
        self.f_c = _mlp(len(lay.collision_part) + 12, [decoupling])
        self.integration = nn.Sequential(_mlp(3 * decoupling, [integration, integration // 2]),
                                         nn.Linear(integration // 2, 1))

    def forward(self, obs: th.Tensor, act: th.Tensor) -> th.Tensor:
        ft = self.f_t(th.cat([obs.index_select(1, self.idx_t), act], dim=1))
        fb = self.f_b(th.cat([obs.index_select(1, self.idx_b), act], dim=1))
        fc = self.f_c(th.cat([obs.index_select(1, self.idx_c), act], dim=1))
        return self.integration(th.cat([ft, fb, fc], dim=1))


class MlpQNet(nn.Module):
    def __init__(self, n_obs: int, widths: tuple[int, ...]) -> None:
        super().__init__()
        self.net = nn.Sequential(_mlp(n_obs + 12, list(widths)), nn.Linear(widths[-1], 1))

    def forward(self, obs: th.Tensor, act: th.Tensor) -> th.Tensor:
        return self.net(th.cat([obs, act], dim=1))


def build_actor_net(arch: str, layout: str, preset: Preset) -> nn.Module:
    if arch == "decoupled":
        return DecoupledActorNet(layout, preset.decoupling, preset.actor_integration)
    if arch == "mlp":
        return MlpActorNet(get_layout(layout).size, preset.mlp_actor)
    raise ValueError(f"unknown architecture {arch!r}; expected decoupled or mlp")


def build_q_net(arch: str, layout: str, preset: Preset) -> nn.Module:
    if arch == "decoupled":
        return DecoupledQNet(layout, preset.decoupling, preset.critic_integration)
    if arch == "mlp":
        return MlpQNet(get_layout(layout).size, preset.mlp_critic)
    raise ValueError(f"unknown architecture {arch!r}; expected decoupled or mlp")


class StructuredActor(Actor):
    """SB3's squashed-Gaussian SAC actor with the mean/log-std network replaced."""

    def __init__(self, *args, arch: str, layout: str, preset: str, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.arch, self.layout, self.preset_name = arch, layout, preset
        self.net = build_actor_net(arch, layout, PRESETS[preset])
        # the parent's default MLP heads are unused
        self.latent_pi, self.mu, self.log_std = nn.Identity(), nn.Identity(), nn.Identity()

    def get_action_dist_params(self, obs):
        features = self.extract_features(obs, self.features_extractor)
        mean, log_std = self.net(features)
        log_std = th.clamp(log_std, LOG_STD_MIN, LOG_STD_MAX)
        return mean, log_std, {}

    def deterministic(self, obs: th.Tensor) -> th.Tensor:
        """tanh(mean): the action the robot runs, in [-1, 1] (distribution-free, for export)."""
        mean, _ = self.net(obs)
        return th.tanh(mean)


class StructuredCritic(BaseModel):
    """`n_critics` Q networks of the chosen architecture; SB3's ContinuousCritic interface."""

    def __init__(self, observation_space: spaces.Space, action_space: spaces.Box, features_extractor: nn.Module,
                 features_dim: int, arch: str, layout: str, preset: str, n_critics: int = 2,
                 share_features_extractor: bool = False, normalize_images: bool = True, **_unused) -> None:
        super().__init__(observation_space, action_space, features_extractor=features_extractor,
                         normalize_images=normalize_images)
        self.share_features_extractor = share_features_extractor
        self.n_critics = n_critics
        self.q_networks = nn.ModuleList([build_q_net(arch, layout, PRESETS[preset]) for _ in range(n_critics)])

    def forward(self, obs: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, ...]:
        with th.set_grad_enabled(not self.share_features_extractor):
            features = self.extract_features(obs, self.features_extractor)
        return tuple(q(features, actions) for q in self.q_networks)

    def q1_forward(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        with th.no_grad():
            features = self.extract_features(obs, self.features_extractor)
        return self.q_networks[0](features, actions)


def compose_residual(obs: th.Tensor, correction: th.Tensor, layout: str, scale: float) -> th.Tensor:
    """A residual policy's action: the observation's goal hint plus `scale` × its correction (both in
    [-1, 1], role order), clipped to [-1, 1]. `scale` 0: the correction is the action."""
    if not scale:
        return correction
    idx = th.as_tensor(get_layout(layout).expert_indices("goal"))
    return th.clamp(obs[..., idx] + scale * correction, -1.0, 1.0)


class StructuredSACPolicy(SACPolicy):
    """SACPolicy whose actor and critic come from `arch` ("decoupled" | "mlp") and a preset.
    `residual`: the scale of a residual policy's correction on the goal hint (0: a plain policy);
    kept with the checkpoint, the environment composes the action (`sim.env.EnvConfig.residual`)."""

    def __init__(self, *args, arch: str = "decoupled", layout: str = "relative", preset: str = "cpu",
                 residual: float = 0.0, **kwargs) -> None:
        self._arch, self._layout, self._preset, self.residual = arch, layout, preset, float(residual)
        super().__init__(*args, **kwargs)

    def make_actor(self, features_extractor=None) -> StructuredActor:
        kw = self._update_features_extractor(self.actor_kwargs, features_extractor)
        return StructuredActor(**kw, arch=self._arch, layout=self._layout, preset=self._preset).to(self.device)

    def make_critic(self, features_extractor=None) -> StructuredCritic:
        kw = self._update_features_extractor(self.critic_kwargs, features_extractor)
        return StructuredCritic(**kw, arch=self._arch, layout=self._layout, preset=self._preset).to(self.device)

    def _get_constructor_parameters(self) -> dict:
        data = super()._get_constructor_parameters()
        data.update(arch=self._arch, layout=self._layout, preset=self._preset, residual=self.residual)
        return data


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
