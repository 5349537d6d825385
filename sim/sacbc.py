"""SAC+BC: Soft Actor-Critic (stable-baselines3) regularised towards demonstrations.

The algorithm only; the demonstrations and DAgger live in `sim.demos`, the training run in
`sim.train`.
"""

from __future__ import annotations

import numpy as np
import torch as th
from stable_baselines3 import SAC


class WarmupSAC(SAC):
    """SAC with two additions for learning from demonstrations (SAC+BC, after TD3+BC):

    - the actor's learning rate is 0 for the first `critic_warmup` env steps, so the critic learns the
      value of the behaviour-cloned policy before the actor follows its gradient;
    - the actor loss is the SAC loss normalised by the mean |Q| of the batch, times `bc_alpha`, plus
      the mean squared error between tanh(mean) and the demonstrated action on a demo batch.
    - with `bc_filter` (the Q filter of Nair et al. 2018), the BC term counts only in the states where
      the critic rates the demonstrated action at least as high as the actor's own (within
      `bc_filter_margin`, reward units): demonstrations start the policy but do not cap it where
      the critic has learnt that the teacher's way ends worse (e.g. in a collision).
    Critic, target networks and the entropy coefficient are updated exactly as in SAC.
    """

    critic_warmup: int = 0
    bc_alpha: float = 2.5
    actor_lr: float | None = None
    demo_obs: th.Tensor | None = None
    demo_act: th.Tensor | None = None
    hint_idx: list[int] | None = None  # set: BC also on the replay batch, labelled by the observation's IK hint
    bc_filter: bool = False
    zero_label: bool = False  # set: BC also on the replay batch, towards no correction (a residual policy)
    bc_filter_margin: float = 1.0

    def _update_learning_rate(self, optimizers) -> None:
        super()._update_learning_rate(optimizers)
        frozen = self.num_timesteps < self.critic_warmup
        for g in self.actor.optimizer.param_groups:
            if frozen:
                g["lr"] = 0.0
            elif self.actor_lr is not None:
                g["lr"] = self.actor_lr

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        from stable_baselines3.common.utils import polyak_update
        from torch.nn import functional as F

        if self.demo_obs is None:
            return super().train(gradient_steps, batch_size)
        self.policy.set_training_mode(True)
        optimizers = [self.actor.optimizer, self.critic.optimizer]
        if self.ent_coef_optimizer is not None:
            optimizers.append(self.ent_coef_optimizer)
        self._update_learning_rate(optimizers)
        actor_frozen = self.num_timesteps < self.critic_warmup
        for _ in range(gradient_steps):
            data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)
            actions_pi, log_prob = self.actor.action_log_prob(data.observations)
            log_prob = log_prob.reshape(-1, 1)
            if self.ent_coef_optimizer is not None and self.log_ent_coef is not None:
                ent_coef = th.exp(self.log_ent_coef.detach())
                if not actor_frozen:  # a frozen actor cannot meet the entropy target; do not chase it
                    ent_loss = -(self.log_ent_coef * (log_prob + self.target_entropy).detach()).mean()
                    self.ent_coef_optimizer.zero_grad()
                    ent_loss.backward()
                    self.ent_coef_optimizer.step()
            else:
                ent_coef = self.ent_coef_tensor
            with th.no_grad():
                next_a, next_logp = self.actor.action_log_prob(data.next_observations)
                next_q = th.cat(self.critic_target(data.next_observations, next_a), dim=1).min(dim=1, keepdim=True)[0]
                next_q = next_q - ent_coef * next_logp.reshape(-1, 1)
                target_q = data.rewards + (1 - data.dones) * self.gamma * next_q
            current = self.critic(data.observations, data.actions)
            critic_loss = 0.5 * sum(F.mse_loss(q, target_q) for q in current)
            self.critic.optimizer.zero_grad()
            critic_loss.backward()
            self.critic.optimizer.step()
            if not actor_frozen:
                q_pi = th.cat(self.critic(data.observations, actions_pi), dim=1).min(dim=1, keepdim=True)[0]
                lam = self.bc_alpha / q_pi.abs().mean().detach().clamp(min=1e-3)
                idx = th.randint(0, len(self.demo_obs), (batch_size,))
                bc, kept = self._bc(self.demo_obs[idx], self.demo_act[idx])
                if self.hint_idx is not None or self.zero_label:  # the expert's label is known in every state
                    label = (th.zeros_like(actions_pi) if self.zero_label
                             else data.observations[:, self.hint_idx].clamp(-1.0, 1.0))
                    bc_b, kept_b = self._bc(data.observations, label)
                    bc, kept = 0.5 * bc + 0.5 * bc_b, 0.5 * (kept + kept_b)
                self.logger.record("train/bc_kept", kept)
                actor_loss = lam * (ent_coef * log_prob - q_pi).mean() + bc
                self.actor.optimizer.zero_grad()
                actor_loss.backward()
                self.actor.optimizer.step()
                self.logger.record("train/bc_loss", float(bc.detach()))
                self.logger.record("train/actor_loss", float(actor_loss.detach()))
            polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)
            polyak_update(self.batch_norm_stats, self.batch_norm_stats_target, 1.0)
            self.logger.record("train/critic_loss", float(critic_loss.detach()))
            self.logger.record("train/ent_coef", float(ent_coef))
        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")

    def _bc(self, obs: th.Tensor, label: th.Tensor) -> tuple[th.Tensor, float]:
        """The BC loss of the actor's deterministic action against `label` on `obs`, and the share of
        the states it counts in (all of them unless `bc_filter`)."""
        mean, _ = self.actor.net(obs)
        act = th.tanh(mean)
        err = ((act - label) ** 2).mean(dim=1)
        if not self.bc_filter:
            return err.mean(), 1.0
        with th.no_grad():
            q_label = th.cat(self.critic(obs, label), dim=1).min(dim=1)[0]
            q_actor = th.cat(self.critic(obs, act), dim=1).min(dim=1)[0]
            keep = (q_label + self.bc_filter_margin >= q_actor).float()
        return (err * keep).mean(), float(keep.mean())

    def set_demos(self, demos: list) -> None:
        self.demo_obs = th.as_tensor(np.stack([d[0] for d in demos]), dtype=th.float32)
        self.demo_act = th.as_tensor(np.stack([d[2] for d in demos]), dtype=th.float32)
