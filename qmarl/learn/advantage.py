"""Advantage and return estimators of the CTDE trainer, for (T, K) batches of rounds.

* ``td_errors``: the paper's TD error (Algorithm 1, eq. for ``y_t``)
  ``y_t = r_t + gamma V_{phi^T}(s_{t+1}) - V_phi(s_t)`` on the target critic ``phi^T``; it is
  both the actor's weight (eq. for ``L_actor``) and the critic's residual (eq. for
  ``L_critic``, ``sum_t y_t^2``).
* ``gae``: generalised advantage estimation (Schulman et al., "High-Dimensional Continuous
  Control Using Generalized Advantage Estimation", arXiv:1506.02438, section 3): the TD
  residual ``delta_t`` on the online critic and ``A_t = sum_l (gamma lambda)^l delta_{t+l}``,
  computed backwards; the critic regresses on the lambda-returns ``A_t + V(s_t)``.

Both bootstrap with 0 after the episode's last round (``done_t = 1``).
"""

from __future__ import annotations

import torch

from qmarl.models.codec import FACTOR_CREDIT, REWARD_TERMS

__all__ = [
    "agent_values",
    "credit_matrix",
    "factor_advantages",
    "factor_log_probs",
    "gae",
    "td_errors",
]


def td_errors(critic, target, states, obs, rewards, next_states, next_obs, dones, gamma: float):
    """``y_t = r_t + gamma V_target(s_{t+1}) (1 - done_t) - V(s_t)`` for (T, K) batches."""
    t, k = rewards.shape
    v = critic(states.reshape(t * k, -1), obs.reshape(t * k, *obs.shape[2:])).reshape(t, k)
    with torch.no_grad():
        v_next = target(
            next_states.reshape(t * k, -1), next_obs.reshape(t * k, *obs.shape[2:])
        ).reshape(t, k)
    return rewards + gamma * v_next * (1.0 - dones) - v


def agent_values(critic, states: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
    """(B, N) per-agent values: the VDN heads ``v(z^n)`` where the critic has them, else the
    centralised ``V(s) / N`` (a state-only baseline, so the policy gradient stays unbiased)."""
    return critic.per_agent_terms(states, obs).sum(dim=-1)


@torch.no_grad()
def gae(critic, b: dict, rewards: torch.Tensor, gamma: float, lam: float):
    """Generalised advantage estimation on the online critic, for (T, K) batches, (T, K, N)
    with per-agent reward shares, or (T, K, N, J) with the shares split into J reward terms
    (one GAE per term against the critic's value of that term; GAE is linear in the rewards
    and values, so a factor's advantage is the sum of its terms', :func:`factor_advantages`).

    ``delta_t = r_t + gamma V(s_{t+1}) (1 - done_t) - V(s_t)``,
    ``A_t = delta_t + gamma lambda (1 - done_t) A_{t+1}``; returns ``(A, A + V)``, the second
    being the lambda-returns the critic regresses on (summed over agents for shares and terms).
    """
    t, k = rewards.shape[:2]
    obs = b["obs"].shape[2:]

    def value(states, o):
        s, o = states.reshape(t * k, -1), o.reshape(t * k, *obs)
        if rewards.dim() == 4:
            return critic.per_agent_terms(s, o).reshape(t, k, *rewards.shape[2:])
        if rewards.dim() == 3:
            return agent_values(critic, s, o).reshape(t, k, -1)
        return critic(s, o).reshape(t, k)

    v, v_next = value(b["states"], b["obs"]), value(b["next_states"], b["next_obs"])
    not_done = (1.0 - b["dones"]).reshape(t, k, *([1] * (rewards.dim() - 2)))
    delta = rewards + gamma * v_next * not_done - v
    adv = torch.zeros_like(delta)
    running = torch.zeros_like(delta[0])
    for i in range(t - 1, -1, -1):
        running = delta[i] + gamma * lam * not_done[i] * running
        adv[i] = running
    returns = adv + v
    return adv, returns.sum(dim=2) if rewards.dim() >= 3 else returns


def factor_advantages(term_adv: torch.Tensor) -> torch.Tensor:
    """(..., J) per-term advantages -> (..., 3) per action factor (destination, quantity, QC):
    factor f's advantage is the sum of the advantages of the terms ``FACTOR_CREDIT[f]`` lists."""
    return term_adv @ credit_matrix().to(term_adv)


def factor_log_probs(log_pi: torch.Tensor, actions: torch.Tensor, layout) -> torch.Tensor:
    """(B, 3) ``log pi_f(a_f | z)`` of each factor's chosen value (destination ``i``, quantity
    ``p``, QC ``q``), the marginals of the joint ``log_pi`` (B, A) over ``a = (i |P| + p) 2 + q``.
    For a factored policy (the factored readout) the three sum to ``log pi(a | z)``, so the
    per-factor policy gradient ``sum_f A_f grad log pi_f`` is the exact gradient's estimator."""
    m, levels, q = layout.factors
    lp = log_pi.reshape(-1, m, levels, q)
    i, p, c = layout.split(actions)
    rows = torch.arange(lp.shape[0], device=lp.device)
    return torch.stack(
        [
            torch.logsumexp(lp, dim=(2, 3))[rows, i],
            torch.logsumexp(lp, dim=(1, 3))[rows, p],
            torch.logsumexp(lp, dim=(1, 2))[rows, c],
        ],
        dim=1,
    )


def credit_matrix() -> torch.Tensor:
    """(J, 3) 0/1: entry (j, f) is 1 when reward term j is credited to action factor f."""
    m = torch.zeros(len(REWARD_TERMS), len(FACTOR_CREDIT))
    for f, terms in enumerate(FACTOR_CREDIT.values()):
        for term in terms:
            m[REWARD_TERMS.index(term), f] = 1.0
    return m
