"""Token groups, the block-causal teacher-forcing mask, VideoClean and the touch-aware bias.

Blocks are numbered as in the README's "Indexing and time": block 0 is the clean condition
(latent frame 0); blocks 1..C are the causal blocks, each with its video and touch latents, its
actions and one state token (the state at the block's anchor u_c). As in DreamZero's teacher
forcing, the sequence holds clean copies of blocks 0..C-1 (the observed past) and noisy copies
of blocks 1..C, grouped by modality and ordered by block:

    [clean video] [clean touch] | [noisy video] [noisy touch] [action] [state]

App. B lists the noisy video right after the condition; here the clean part comes first, so
that at inference the past is a prefix whose keys and values are cached. Attention with a mask
and per-token RoPE positions does not see the order. Who may read whom, for a query of block i
(every token also reads itself):

    clean video     clean video of blocks <= i
    clean touch     clean touch and clean video of blocks <= i
    noisy video     clean video of blocks < i; noisy video, action and state of block i
    noisy touch     clean video and touch of blocks < i; noisy video, touch, action, state of i
    action          as noisy touch
    state           itself (it is conditioning, as in DreamZero)

Without VideoClean, video queries also read the touch keys that the block-causal rule admits.
With it, video still reads its block's action keys, and actions read touch: from the second
layer on touch reaches video through them, as eq:videoclean's literal rule allows (tested).
"""

from dataclasses import dataclass, field

import torch
import torch.nn.functional as F

# Token groups. G(q) = V for video and G(k) = T for both tactile groups (eq:videoclean).
VIDEO, TACTILE_HISTORY, FUTURE_TACTILE, ACTION, STATE = range(5)
GROUP_NAMES = ("video", "tactile_history", "future_tactile", "action", "state")


@dataclass
class TokenLayout:
    """One row per token, in sequence order."""

    group: torch.Tensor  # (N,) long, one of the group ids above
    block: torch.Tensor  # (N,) long, causal block 0..C
    clean: torch.Tensor  # (N,) bool, a clean (context) copy rather than a noisy target
    frame: torch.Tensor  # (N,) long: latent frame (video, touch), action step (action), else -1
    patch: torch.Tensor  # (N,) long, the token's patch inside its latent frame (else 0)
    runs: list = field(init=False, repr=False, compare=False)  # [(group, clean, slice)]

    def __post_init__(self):
        # Each (group, clean) run is contiguous, so the model reads its tokens as a slice.
        key, self.runs, start = list(zip(self.group.tolist(), self.clean.tolist())), [], 0
        for i in range(1, len(key) + 1):
            if i == len(key) or key[i] != key[start]:
                self.runs.append((*key[start], slice(start, i)))
                start = i

    def __len__(self):
        return self.group.numel()

    def span(self, group: int, clean: bool) -> slice:
        """The tokens of `group`'s clean or noisy copies (an empty slice if there are none)."""
        hits = [s for g, c, s in self.runs if (g, c) == (group, clean)] or [slice(0, 0)]
        if len(hits) > 1:
            raise ValueError(f"the {GROUP_NAMES[group]} tokens ({clean=}) are not contiguous")
        return hits[0]

    def select(self, keep) -> "TokenLayout":
        return TokenLayout(self.group[keep], self.block[keep], self.clean[keep],
                           self.frame[keep], self.patch[keep])

    def levels(self, block_level: torch.Tensor) -> torch.Tensor:
        """Per-token noise levels (B, N) from per-block levels (B, C): 0 on clean copies, else
        the block's level (DreamZero gives a state token its block's action timestep)."""
        dev = block_level.device
        index = (self.block.to(dev) - 1).clamp(min=0).expand(block_level.shape[0], -1)
        return torch.where(self.clean.to(dev), 0.0, block_level.gather(1, index))


def token_layout(blocks: int, latents_per_block: int, video_tokens: int, tactile_tokens: int,
                 actions_per_block: int, tactile: bool = True, now: int | None = None):
    """The training sequence (clean blocks 0..C-1, noisy blocks 1..C), or with `now` = i the
    sampling sequence of block i (clean blocks 0..i-1, noisy block i). *_tokens: per frame."""
    lo, hi = (1, blocks) if now is None else (now, now)
    lpb, apb = latents_per_block, actions_per_block
    clean = torch.arange(0, (hi - 1) * lpb + 1)  # latent frames of clean blocks 0..hi-1
    noisy = torch.arange((lo - 1) * lpb + 1, hi * lpb + 1)  # and of noisy blocks lo..hi
    runs = [(VIDEO, True, clean, video_tokens), (TACTILE_HISTORY, True, clean, tactile_tokens),
            (VIDEO, False, noisy, video_tokens), (FUTURE_TACTILE, False, noisy, tactile_tokens)]
    cols = []  # per run: (group, block, clean, frame, patch)
    for g, is_clean, frames, per in runs if tactile else runs[0::2]:
        f = frames.repeat_interleave(per)
        cols.append((torch.full_like(f, g), torch.where(f == 0, 0, (f - 1) // lpb + 1),
                     torch.full(f.shape, is_clean), f, torch.arange(per).repeat(len(frames))))
    steps, states = torch.arange((lo - 1) * apb, hi * apb), torch.arange(lo, hi + 1)
    for g, block, frame in ((ACTION, steps // apb + 1, steps),
                            (STATE, states, torch.full_like(states, -1))):
        cols.append((torch.full_like(block, g), block, torch.zeros(block.shape, dtype=torch.bool),
                     frame, torch.zeros_like(block)))
    return TokenLayout(*(torch.cat(c) for c in zip(*cols)))


def is_touch(group: torch.Tensor) -> torch.Tensor:
    """Which of these group ids are tactile tokens, clean history or noisy future."""
    return (group == TACTILE_HISTORY) | (group == FUTURE_TACTILE)


def build_mask(layout: TokenLayout, videoclean: bool) -> torch.Tensor:
    """M^causal, and with `videoclean` eq:videoclean (eq:appendix_videoclean): the allowed-matrix
    (N_query, N_key), True where query q may read key k (the table in the module docstring)."""
    g, b, c = layout.group, layout.block, layout.clean
    gq, gk, bq, bk, cq, ck = g[:, None], g[None, :], b[:, None], b[None, :], c[:, None], c[None, :]
    video_q, video_k = gq == VIDEO, gk == VIDEO
    touch_q, touch_k = is_touch(gq), is_touch(gk)

    clean_upto = ck & (bk <= bq)  # clean keys of blocks <= i
    past = ck & (bk < bq)  # clean keys of blocks < i
    own = ~ck & (bk == bq)  # noisy video and touch, action and state of block i
    video_sees = video_k | (touch_k & (not videoclean))  # eq:videoclean: V queries, T keys

    clean_video = video_q & cq & clean_upto & video_sees
    clean_touch = touch_q & cq & clean_upto & (video_k | touch_k)
    noisy_video = video_q & ~cq & ((past & video_sees) | (own & (video_sees | (gk == ACTION)
                                                                | (gk == STATE))))
    readers = (touch_q | (gq == ACTION)) & ~cq & (past | own)
    allowed = clean_video | clean_touch | noisy_video | readers
    return allowed | torch.eye(len(layout), dtype=torch.bool)


def logit_mask(layout: TokenLayout, allowed: torch.Tensor,
               block_bias: torch.Tensor | None = None) -> torch.Tensor:
    """What eq:biased_attention (eq:appendix_attention_logit) adds to q k / sqrt(d), as one
    float mask (B or 1, 1, N, N): M^causal + M^vc (0 where `allowed` (N, N), else -inf) plus
    I^c b_c, block c's bias (column c - 1 of block_bias (B, C)) on the logit of each action
    query of block c reading a noisy future-touch key of block c."""
    mask = torch.zeros(allowed.shape, device=allowed.device).masked_fill(~allowed, -torch.inf)
    if block_bias is None:
        return mask[None, None]
    g, b = layout.group.to(allowed.device), layout.block.to(allowed.device)
    same = (g == ACTION)[:, None] & (g == FUTURE_TACTILE)[None, :] & (b[:, None] == b[None, :])
    column = (b - 1).clamp(min=0)[None].expand(block_bias.shape[0], -1)  # (B, N)
    return (mask + same * block_bias.gather(1, column)[:, :, None])[:, None]


def attend(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, mask: torch.Tensor,
           backend: str = "sdpa") -> torch.Tensor:
    """q, k, v: (B, H, N, d); mask: logit_mask's (B or 1, 1, Nq, Nk) -> (B, H, Nq, d). `sdpa` is
    the reference path; `flex` (CUDA) adds the same mask as a FlexAttention score_mod, run
    uncompiled (it materialises the scores: a check of the numerics, not a fast path)."""
    if backend == "sdpa":
        return F.scaled_dot_product_attention(q, k, v, attn_mask=mask.to(q.dtype))
    from torch.nn.attention.flex_attention import flex_attention

    table = mask.expand(q.shape[0], -1, -1, -1)[:, 0].to(q.dtype)  # (B, Nq, Nk), every head

    def score_mod(score, b, h, q_idx, kv_idx):
        return score + table[b, q_idx, kv_idx]

    return flex_attention(q, k, v, score_mod=score_mod)
