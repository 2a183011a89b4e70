"""Flow-matching training loss (MODEL.md section 6).

t ~ Beta(1, 1.5), x_t = (1 - t) eps + t a, target v = a - eps. Masked MSE: each sample's loss
is the mean over its valid entries only, so a sample weighs the same whatever it populates.
K_repeat noise/time draws share one VLM forward pass (one `prepare`).
"""

from __future__ import annotations

import torch

from tether_expert.model.dit import ActionExpert, ExpertContext, Prepared

K_REPEAT = 8
BETA_B = 1.5  # t ~ Beta(1, BETA_B): more weight on noisy times


def step_validity(valid: torch.Tensor) -> torch.Tensor:
    """[B, H] raw per-step flags -> once a step is invalid every later step is too."""
    return torch.cumprod(valid.to(torch.long), dim=1).bool()


def loss_mask(token_mask: torch.Tensor, steps_valid: torch.Tensor,
              hand_valid: torch.Tensor | None = None) -> torch.Tensor:
    """slot mask [B, N_ee, 40] AND step validity [B, H] AND per-hand validity [B, N_ee]
    -> [B, H, N_ee, 40] float."""
    m = token_mask[:, None].bool() & step_validity(steps_valid)[:, :, None, None]
    if hand_valid is not None:
        m = m & hand_valid.bool()[:, None, :, None]
    return m.float()


def sample_time(n: int, *, generator: torch.Generator | None = None,
                dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """t ~ Beta(1, 1.5) by inverse CDF (torch's Beta takes no generator): CDF = 1 - (1-t)^1.5."""
    u = torch.rand(n, generator=generator, dtype=dtype)
    return 1.0 - (1.0 - u) ** (1.0 / BETA_B)


def _repeat_prepared(p: Prepared, k: int) -> Prepared:
    def rep(x):
        return None if x is None else x.repeat_interleave(k, 0)

    def rep_enc(e):
        return type(e)(rep(e.mat), rep(e.cos), rep(e.sin))

    return Prepared(rep(p.static_tokens), rep(p.cond_static), rep(p.token_mask),
                    [(rep(a), rep(b), rep(c)) for a, b, c in p.cross_kv],
                    rep_enc(p.q_vis), rep_enc(p.q_lang), p.n_ee)


def flow_matching_loss(model: ActionExpert, ctx: ExpertContext, actions: torch.Tensor,
                       mask: torch.Tensor, *, k_repeat: int = K_REPEAT,
                       generator: torch.Generator | None = None,
                       t: torch.Tensor | None = None, noise: torch.Tensor | None = None
                       ) -> torch.Tensor:
    """actions: normalised packed [B, H, N_ee, 40]; mask: [B, H, N_ee, 40] (see loss_mask).
    `t` [B*k] / `noise` [B*k, H, N_ee, 40] may be given (tests); otherwise drawn."""
    b = actions.shape[0]
    prep = _repeat_prepared(model.prepare(ctx), k_repeat)
    a = actions.repeat_interleave(k_repeat, 0)
    m = mask.repeat_interleave(k_repeat, 0)
    if t is None:
        t = sample_time(b * k_repeat, generator=generator, dtype=a.dtype)
    if noise is None:
        noise = torch.randn(a.shape, generator=generator, dtype=a.dtype)
    tt = t.to(a.dtype)[:, None, None, None]
    x_t = (1.0 - tt) * noise + tt * a
    target = a - noise
    pred = model.velocity(prep, x_t, t.to(a.dtype))
    per_sample = ((pred - target) ** 2 * m).flatten(1).sum(1) / m.flatten(1).sum(1).clamp_min(1.0)
    return per_sample.mean()
