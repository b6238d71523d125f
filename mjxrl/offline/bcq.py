"""BCQ: Batch-Constrained deep Q-learning (Fujimoto, Meger & Precup 2019), a baseline of thesis chapter 5.

"Off-Policy Deep Reinforcement Learning without Exploration" (ICML 2019, arXiv:1812.02900), with the
authors' continuous-control defaults (``sfujim/BCQ``; docs/algorithms/bcq.md lists them). Per update
(the paper's Algorithm 1, in the authors' order):

1. the conditional VAE G_w(a|s) of the behaviour policy takes one ELBO step (recon MSE + 0.5 KL);
2. the two critics regress onto the soft-clipped double-Q target over n = 10 perturbed VAE actions;
3. the perturbation network xi_phi(s, a) in [-Phi, Phi] ascends Q_1(s, a + xi_phi(s, a)), a ~ G_w(s);
4. the critic and perturbation targets move by Polyak averaging.

Evaluation acts with the argmax-Q_1 of the n perturbed VAE candidates.

The pieces BEAR reuses live here too (it imports them; no copies): the behaviour VAE
(``VAE``, ``make_behaviour_vae``), the shared config block (``VAECriticConfig``), the learner state
and its update skeleton (``VAEActorCritic``, ``init_learner``, ``learner_update``: VAE, critics, actor,
targets), the critic step. The soft-clipped target and the argmax over candidates are
``losses.soft_clipped_target`` / ``losses.argmax_action``, the batch gather ``base.gather_batch``
(re-exported here); uniform row sampling is ``bc.uniform_indices``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

from .. import losses, optim
from ..algos.actor_critic import regress_critic
from ..config import _f
from ..losses import argmax_action, soft_clipped_target
from ..networks import KERNEL_INITS, MLP, CriticEnsemble
from ..types import Transition
from .base import Dataset, OfflineAlgorithm, OfflineSpec, gather_batch
from .bc import uniform_indices

#: Actions of a Dataset are in [-1, 1]: the authors' ``max_action`` is 1 here.
MAX_ACTION = 1.0
#: The VAE encoder's log-std clamp "for numerical stability" (authors' code).
LOG_STD_MIN, LOG_STD_MAX = -4.0, 15.0

_WEIGHT_INITS = tuple(KERNEL_INITS)


@dataclass(frozen=True)
class VAECriticConfig:
    """What BCQ and BEAR share: the behaviour VAE, the critic ensemble, its target, Adam, the batch."""

    vae_hidden_sizes: tuple = _f((750, 750), "hidden units of the VAE encoder and of its decoder")
    latent_size: int = _f(0, "VAE latent dimension (0 = 2 * action_dim, the authors' choice)", minimum=0)
    kl_weight: float = _f(0.5, "weight of the KL term in the VAE loss (authors: 0.5)", minimum=0.0)
    latent_clip: float = _f(
        0.5, "latents drawn for decoding are N(0, 1) clipped to [-latent_clip, latent_clip]", minimum=0.0
    )
    vae_lr: float = _f(1e-3, "Adam learning rate of the VAE (authors: PyTorch's default 1e-3)", minimum=0.0)
    critic_hidden_sizes: tuple = _f((400, 300), "hidden units of every Q network")
    num_critics: int = _f(2, "Q networks in the ensemble (authors: 2)", minimum=1)
    critic_lr: float = _f(1e-3, "Adam learning rate of the critics", minimum=0.0)
    actor_lr: float = _f(1e-3, "Adam learning rate of the actor (BCQ: the perturbation network)", minimum=0.0)
    gamma: float = _f(0.99, "discount factor", minimum=0.0, maximum=1.0)
    tau: float = _f(0.005, "Polyak step of the critic and actor targets", minimum=0.0, maximum=1.0)
    soft_clip_lambda: float = _f(
        0.75,
        "target weight lambda of the ensemble min vs max: lambda min_j Q'_j + (1 - lambda) max_j Q'_j",
        minimum=0.0,
        maximum=1.0,
    )
    num_target_actions: int = _f(10, "actions sampled per next state for the critic target", minimum=1)
    num_eval_actions: int = _f(
        10, "candidate actions per state for the argmax-Q evaluation policy", minimum=1
    )
    eval_seed: int = _f(0, "PRNG seed of the fixed latent/noise draws that make `act` deterministic")
    batch_size: int = _f(100, "mini-batch size the offline loop should draw (authors: 100)", minimum=1)
    weight_init: str = _f(
        "torch_default", "weight initialiser (authors: PyTorch's default)", choices=_WEIGHT_INITS
    )


@dataclass(frozen=True)
class BCQConfig(VAECriticConfig):
    """BCQ hyper-parameters (authors' defaults, sfujim/BCQ; thesis section 5.3.2 uses them unchanged)."""

    actor_hidden_sizes: tuple = _f((400, 300), "hidden units of the perturbation network xi_phi")
    phi: float = _f(0.05, "max perturbation Phi, as a fraction of max_action", minimum=0.0)


class VAE(nn.Module):
    """Conditional VAE of the behaviour policy (BCQ sec. 4, the "generative model" G_w(a|s)).

    Encoder E(s, a) -> (mean, std) of q(z|s, a) over ``latent_size`` dims; decoder D(s, z) ->
    ``MAX_ACTION * tanh(raw)``. Both are ReLU MLPs; the encoder's two linear heads are one output layer.
    """

    hidden_sizes: tuple
    action_size: int
    latent_size: int
    weight_init: str = "torch_default"

    def setup(self):
        self.encoder = MLP(self.hidden_sizes, 2 * self.latent_size, self.weight_init)
        self.decoder = MLP(self.hidden_sizes, self.action_size, self.weight_init)

    def __call__(self, obs: jax.Array, action: jax.Array, noise: jax.Array):
        """obs [..., O], action [..., A], noise [..., L] ~ N(0, 1) -> (recon, mean, log_std).

        recon: [..., A]; mean, log_std: [..., L]. The latent is the reparameterised
        ``mean + std * noise`` (no clipping while training).
        """
        mean, log_std = jnp.split(self.encoder(jnp.concatenate([obs, action], axis=-1)), 2, axis=-1)
        log_std = jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)
        recon, _ = self.decode(obs, mean + jnp.exp(log_std) * noise)
        return recon, mean, log_std

    def decode(self, obs: jax.Array, z: jax.Array) -> tuple[jax.Array, jax.Array]:
        """obs [..., O], z [..., L] -> (action [..., A] in [-M, M], raw pre-tanh output [..., A])."""
        raw = self.decoder(jnp.concatenate([obs, z], axis=-1))
        return MAX_ACTION * jnp.tanh(raw), raw


def vae_loss(
    net: VAE, params: Any, obs: jax.Array, action: jax.Array, noise: jax.Array, kl_weight: float
) -> tuple[jax.Array, tuple[jax.Array, jax.Array]]:
    """Negative ELBO (BCQ sec. 4 / Alg. 1: sum (a - a~)^2 + D_KL(N(mu, sigma) || N(0, 1)), weighted 0.5).

    obs [B, O], action [B, A], noise [B, L]. As the authors' code: both terms are MEANS over batch
    and dimensions (``F.mse_loss`` and ``.mean()``), the KL weighted by ``kl_weight``.
    Returns (loss, (recon_loss, kl)).
    """
    recon, mean, log_std = net.apply(params, obs, action, noise)
    recon_loss = jnp.mean(jnp.square(recon - action))
    kl = -0.5 * jnp.mean(1.0 + 2.0 * log_std - jnp.square(mean) - jnp.exp(2.0 * log_std))
    return recon_loss + kl_weight * kl, (recon_loss, kl)


class BehaviourVAE(NamedTuple):
    """The VAE of the behaviour policy as pure functions (BCQ and BEAR both train and sample it).

    init(key, obs [O], action [A]) -> (params, opt_state)
    step(params, opt_state, obs [B, O], action [B, A], key) -> (params, opt_state, metrics)
    decode(params, obs [..., O], z [..., L]) -> (action [..., A], raw [..., A])
    sample(params, obs [..., O], key, num) -> (action [..., num, A], raw [..., num, A]), latents
        drawn independently per row from the clipped N(0, 1)
    latents(key, shape) -> clipped N(0, 1) latents [*shape, L]
    """

    init: Callable
    step: Callable
    decode: Callable
    sample: Callable
    latents: Callable


def make_behaviour_vae(cfg: VAECriticConfig, action_size: int) -> BehaviourVAE:
    """The behaviour VAE of ``cfg`` (latent 2 * action_size unless ``cfg.latent_size``), Adam(vae_lr)."""
    latent_size = cfg.latent_size or 2 * action_size
    net = VAE(tuple(cfg.vae_hidden_sizes), action_size, latent_size, cfg.weight_init)
    tx = optim.adam(cfg.vae_lr)

    def init(key: jax.Array, obs: jax.Array, action: jax.Array):
        params = net.init(key, obs, action, jnp.zeros(latent_size))
        return params, tx.init(params)

    def step(params: Any, opt_state: Any, obs: jax.Array, action: jax.Array, key: jax.Array):
        noise = jax.random.normal(key, (*obs.shape[:-1], latent_size))
        grad_fn = jax.value_and_grad(vae_loss, argnums=1, has_aux=True)
        (loss, (recon_loss, kl)), grads = grad_fn(net, params, obs, action, noise, cfg.kl_weight)
        params, opt_state = optim.step(tx, params, opt_state, grads)
        return params, opt_state, {"vae_loss": loss, "recon_loss": recon_loss, "kl": kl}

    def decode(params: Any, obs: jax.Array, z: jax.Array):
        return net.apply(params, obs, z, method=VAE.decode)

    def latents(key: jax.Array, shape: tuple) -> jax.Array:
        return jnp.clip(jax.random.normal(key, (*shape, latent_size)), -cfg.latent_clip, cfg.latent_clip)

    def sample(params: Any, obs: jax.Array, key: jax.Array, num: int):
        z = latents(key, (*obs.shape[:-1], num))
        return decode(params, repeat_obs(obs, num), z)

    return BehaviourVAE(init, step, decode, sample, latents)


class Perturbation(nn.Module):
    """BCQ's perturbation model: ``clip(a + Phi * MAX_ACTION * tanh(f(s, a)), -MAX_ACTION, MAX_ACTION)``.

    obs [..., O], action [..., A] -> perturbed action [..., A]; the perturbation is in [-Phi, Phi] * M.
    """

    hidden_sizes: tuple
    action_size: int
    phi: float
    weight_init: str = "torch_default"

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        out = MLP(self.hidden_sizes, self.action_size, self.weight_init)(jnp.concatenate([obs, action], -1))
        return jnp.clip(action + self.phi * MAX_ACTION * jnp.tanh(out), -MAX_ACTION, MAX_ACTION)


def repeat_obs(obs: jax.Array, num: int) -> jax.Array:
    """obs [..., O] -> [..., num, O] (a broadcast, not a copy in the traced program)."""
    return jnp.broadcast_to(obs[..., None, :], (*obs.shape[:-1], num, obs.shape[-1]))


class VAEActorCritic(NamedTuple):
    """One seed's behaviour VAE, actor and critics with targets and Adam states (BCQ's whole state).

    Leaves are unbatched here; the offline loop vmaps a seed axis in front.
    """

    vae: Any
    vae_opt: Any
    actor: Any  # BCQ: the perturbation network xi_phi; BEAR: the tanh-Gaussian policy
    actor_target: Any
    actor_opt: Any
    critic: Any  # leaves [num_critics, ...]
    critic_target: Any
    critic_opt: Any
    num_rows: jax.Array  # int32 scalar: the dataset size, for uniform sampling


class Learner(NamedTuple):
    """The parts of a VAE-constrained actor-critic; an algorithm adds its target and actor step.

    target(state, vae_params, batch, key) -> y [B] (no gradient)
    actor_step(state, vae_params, critic, obs [B, O], key) -> (actor, actor_opt, metrics, aux)
        with vae_params and critic after their steps of this update.
    """

    vae: BehaviourVAE
    critic_net: CriticEnsemble
    critic_tx: optax.GradientTransformation
    actor_tx: optax.GradientTransformation
    tau: float


def init_learner(learner: Learner, actor_init: Callable, key: jax.Array, dataset: Dataset) -> VAEActorCritic:
    """Fresh VAE, actor (``actor_init(key, obs [O], action [A])``) and critics; targets = online copies."""
    key_vae, key_actor, key_critic = jax.random.split(key, 3)
    obs, action = dataset.obs[0], dataset.action[0]
    vae_params, vae_opt = learner.vae.init(key_vae, obs, action)
    actor = actor_init(key_actor, obs, action)
    critic = learner.critic_net.init(key_critic, obs, action)
    return VAEActorCritic(
        vae=vae_params,
        vae_opt=vae_opt,
        actor=actor,
        actor_target=actor,
        actor_opt=learner.actor_tx.init(actor),
        critic=critic,
        critic_target=critic,
        critic_opt=learner.critic_tx.init(critic),
        num_rows=jnp.asarray(dataset.size, jnp.int32),
    )


def _mse(q: jax.Array, y: jax.Array, weights: jax.Array | None):
    return losses.critic_loss(q, y, weights)


def learner_update(
    learner: Learner,
    target: Callable,
    actor_step: Callable,
    state: VAEActorCritic,
    dataset: Dataset,
    indices: jax.Array,
    key: jax.Array,
):
    """One iteration in both authors' order: VAE, critics (onto ``target``), actor, Polyak targets.

    Rows ``indices: [B]`` of ``dataset``. Returns (state, metrics, aux of ``actor_step``).
    """
    batch = gather_batch(dataset, indices)
    key_vae, key_target, key_actor = jax.random.split(key, 3)
    vae_params, vae_opt, metrics = learner.vae.step(
        state.vae, state.vae_opt, batch.obs, batch.action, key_vae
    )
    y = target(state, vae_params, batch, key_target)
    # The critic update every learner shares: each critic's mean squared error onto y [B] (both authors).
    critic, critic_opt, critic_metrics, _ = regress_critic(
        learner.critic_net.apply,
        _mse,
        learner.critic_tx,
        state.critic,
        state.critic_opt,
        batch.obs,
        batch.action,
        y,
    )
    actor, actor_opt, actor_metrics, aux = actor_step(state, vae_params, critic, batch.obs, key_actor)
    state = state._replace(
        vae=vae_params,
        vae_opt=vae_opt,
        actor=actor,
        actor_opt=actor_opt,
        critic=critic,
        critic_opt=critic_opt,
        critic_target=losses.polyak(state.critic_target, critic, learner.tau),
        actor_target=losses.polyak(state.actor_target, actor, learner.tau),
    )
    return state, {**metrics, **critic_metrics, **actor_metrics}, aux


def make_learner(cfg: VAECriticConfig, action_size: int) -> Learner:
    """The behaviour VAE, critic ensemble and Adam optimisers of ``cfg``."""
    critic_net = CriticEnsemble(tuple(cfg.critic_hidden_sizes), cfg.num_critics, cfg.weight_init)
    return Learner(
        make_behaviour_vae(cfg, action_size),
        critic_net,
        optim.adam(cfg.critic_lr),
        optim.adam(cfg.actor_lr),
        cfg.tau,
    )


BCQState = VAEActorCritic


def make(cfg: BCQConfig, obs_size: int, action_size: int) -> OfflineAlgorithm:
    """BCQ as an OfflineAlgorithm over ``BCQState``."""
    del obs_size  # shapes come from the dataset at init
    learner = make_learner(cfg, action_size)
    vae, critic_net = learner.vae, learner.critic_net
    actor_net = Perturbation(tuple(cfg.actor_hidden_sizes), action_size, cfg.phi, cfg.weight_init)

    def critic_target(state: BCQState, vae_params: Any, batch: Transition, key: jax.Array) -> jax.Array:
        """y [B]: soft clipped double Q over n perturbed VAE actions at s' (BCQ Alg. 1)."""
        n = cfg.num_target_actions
        sampled, _ = vae.sample(vae_params, batch.next_obs, key, n)  # [B, n, A]
        next_obs = repeat_obs(batch.next_obs, n)  # [B, n, O]
        next_action = actor_net.apply(state.actor_target, next_obs, sampled)
        q_next = critic_net.apply(state.critic_target, next_obs, next_action)  # [B, n, N]
        v_next = soft_clipped_target(q_next, cfg.soft_clip_lambda)
        return losses.td_target(batch.reward, batch.discount, v_next, cfg.gamma)

    def actor_step(state: BCQState, vae_params: Any, critic: Any, obs: jax.Array, key: jax.Array):
        """Ascend Q_1(s, a + xi_phi(s, a)), a ~ G_w(s) (BCQ Alg. 1, perturbation update)."""
        sampled, _ = vae.sample(vae_params, obs, key, 1)
        sampled = jax.lax.stop_gradient(sampled[..., 0, :])  # [B, A]

        def loss_fn(actor):
            perturbed = actor_net.apply(actor, obs, sampled)
            q1 = losses.reduce_q(critic_net.apply(critic, obs, perturbed), "first")
            return -jnp.mean(q1), jnp.mean(jnp.abs(perturbed - sampled))

        (loss, perturbation), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.actor)
        actor, actor_opt = optim.step(learner.actor_tx, state.actor, state.actor_opt, grads)
        return actor, actor_opt, {"actor_loss": loss, "perturbation_abs": perturbation}, None

    def init(key: jax.Array, dataset: Dataset) -> BCQState:
        return init_learner(learner, actor_net.init, key, dataset)

    def update(state: BCQState, dataset: Dataset, indices: jax.Array, key: jax.Array, step: jax.Array):
        """One BCQ iteration on rows ``indices: [B]``: VAE, critics, perturbation, targets."""
        del step  # BCQ has no phases
        state, metrics, _ = learner_update(learner, critic_target, actor_step, state, dataset, indices, key)
        return state, metrics

    def act(state: BCQState, obs: jax.Array) -> jax.Array:
        """obs [..., O] -> the argmax-Q_1 of n perturbed VAE candidates [..., A].

        The n latents are one fixed draw (``cfg.eval_seed``) shared by every state, so the policy is
        a deterministic function of the observation (the authors draw fresh latents per call).
        """
        n = cfg.num_eval_actions
        z = vae.latents(jax.random.PRNGKey(cfg.eval_seed), (n,))  # [n, L]
        reps = repeat_obs(obs, n)  # [..., n, O]
        sampled, _ = vae.decode(state.vae, reps, jnp.broadcast_to(z, (*reps.shape[:-1], z.shape[-1])))
        candidates = actor_net.apply(state.actor, reps, sampled)
        q1 = losses.reduce_q(critic_net.apply(state.critic, reps, candidates), "first")  # [..., n]
        return argmax_action(q1, candidates)

    def sample_indices(state: BCQState, key: jax.Array, batch_size: int) -> jax.Array:
        return uniform_indices(key, state.num_rows, batch_size)

    return OfflineAlgorithm(init, update, act, sample_indices)


BCQ = OfflineSpec(BCQConfig, make)
