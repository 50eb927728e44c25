"""Token groups, the block-causal teacher-forcing mask, VideoClean and the touch-aware bias.

Blocks: 0 is the clean condition (latent frame 0 and the current state); blocks 1..C are the
future. As in DreamZero's teacher forcing, the sequence holds clean copies of video and touch
for blocks 0..C-1 (the observed past; at inference the KV cache) and noisy copies for blocks
1..C, grouped by modality and ordered by block inside each group (App. B):

    [clean + noisy video] [clean tactile history] [noisy future tactile] [action] [state]

Who may read whom, for a query of block i (every token also reads itself):

    clean video     clean video of blocks <= i
    clean touch     clean touch and clean video of blocks <= i
    noisy video     clean video of blocks < i; noisy video, action and state of block i
    noisy touch     clean video and touch of blocks < i; noisy video, touch, action, state of i
    action          as noisy touch
    state           itself (it is conditioning, as in DreamZero)

Without VideoClean, video queries also read the touch keys the block-causal rule admits.
VideoClean (Eq. 10) has two readings, `Config.videoclean_rule`:
    literal  no video query reads a tactile key; noisy video still reads its block's action
             (the paper's rule, the default). Action tokens read touch, so from the second
             layer on touch can reach video through them.
    closed   video queries read no action keys either, which makes the visual stream exactly
             independent of touch at any depth (tested).
"""

from dataclasses import dataclass, field

import torch
import torch.nn.functional as F

# Token groups. G(q) = V for both video groups and G(k) = T for both tactile groups (Eq. 10).
VIDEO, TACTILE_HISTORY, FUTURE_TACTILE, ACTION, STATE = range(5)
GROUP_NAMES = ("video", "tactile_history", "future_tactile", "action", "state")


@dataclass
class TokenLayout:
    """One row per token, in sequence order."""

    group: torch.Tensor  # (N,) long, one of the group ids above
    block: torch.Tensor  # (N,) long, causal block 0..C
    clean: torch.Tensor  # (N,) bool, a clean (context) copy rather than a noisy target
    frame: torch.Tensor  # (N,) long, latent frame for video/touch, chunk index for action, else -1
    spans: dict = field(init=False, repr=False, compare=False)  # (group, clean) -> slice

    def __post_init__(self):
        # Each (group, clean) run is contiguous in the layouts the model builds, so it reads its
        # tokens as a slice: a view, with no index tensors or data-dependent shapes per step.
        self.spans = {}
        for g in self.group.unique().tolist():
            for c in (False, True):
                idx = self.where(g, c).nonzero()[:, 0].tolist()
                if idx:
                    whole = idx == list(range(idx[0], idx[-1] + 1))
                    self.spans[g, c] = slice(idx[0], idx[-1] + 1) if whole else None

    def __len__(self):
        return self.group.numel()

    def span(self, group: int, clean: bool) -> slice:
        """The tokens of `group`'s clean or noisy copies as a slice (empty if there are none)."""
        hit = self.spans.get((group, clean), slice(0, 0))
        if hit is None:
            raise ValueError(f"the {GROUP_NAMES[group]} tokens ({clean=}) are not contiguous")
        return hit

    def select(self, keep: torch.Tensor) -> "TokenLayout":
        return TokenLayout(self.group[keep], self.block[keep], self.clean[keep], self.frame[keep])

    def levels(self, block_level: torch.Tensor) -> torch.Tensor:
        """Per-token noise levels (B, N) from per-block levels (B, C): 0 on clean copies.

        Noisy video and touch, actions and the state take their block's level; DreamZero gives a
        state token its block's action timestep (its `timestep_action[:, ::stride]`).
        """
        per_block = block_level.gather(1, (self.block.to(block_level.device) - 1).clamp(min=0)
                                       .expand(block_level.shape[0], -1))
        return torch.where(self.clean.to(block_level.device), 0.0, per_block)

    def where(self, group: int, clean: bool | None = None) -> torch.Tensor:
        hit = self.group == group
        return hit if clean is None else hit & (self.clean == clean)


def block_of_frame(frame: torch.Tensor, latents_per_block: int) -> torch.Tensor:
    """Latent frame 0 is block 0; frames 1 + (c - 1) L .. c L are block c."""
    return torch.where(frame == 0, 0, (frame - 1) // latents_per_block + 1)


def token_layout(blocks: int, latents_per_block: int, video_tokens_per_frame: int,
                 tactile_tokens_per_frame: int, actions_per_block: int,
                 tactile: bool = True) -> TokenLayout:
    """The training sequence: clean copies of blocks 0..C-1, noisy copies of blocks 1..C."""
    rows = []  # (group, clean, frame, tokens per frame, frames)

    def frames(lo, hi):
        return torch.arange(lo, hi)

    last_clean = (blocks - 1) * latents_per_block  # newest latent frame of clean block C-1
    noisy = frames(1, blocks * latents_per_block + 1)
    rows.append((VIDEO, True, frames(0, last_clean + 1), video_tokens_per_frame))
    rows.append((VIDEO, False, noisy, video_tokens_per_frame))
    if tactile:
        rows.append((TACTILE_HISTORY, True, frames(0, last_clean + 1), tactile_tokens_per_frame))
        rows.append((FUTURE_TACTILE, False, noisy, tactile_tokens_per_frame))
    group, block, clean, frame = [], [], [], []
    for g, is_clean, f, per in rows:
        f = f.repeat_interleave(per)
        group.append(torch.full_like(f, g))
        block.append(block_of_frame(f, latents_per_block))
        clean.append(torch.full(f.shape, is_clean))
        frame.append(f)
    chunk = torch.arange(blocks * actions_per_block)
    group += [torch.full_like(chunk, ACTION), torch.full((blocks,), STATE)]
    block += [chunk // actions_per_block + 1, torch.arange(1, blocks + 1)]
    clean += [torch.zeros(chunk.shape, dtype=torch.bool), torch.zeros(blocks, dtype=torch.bool)]
    frame += [chunk, torch.full((blocks,), -1)]
    return TokenLayout(torch.cat(group), torch.cat(block), torch.cat(clean), torch.cat(frame))


VIDEOCLEAN_RULES = ("literal", "closed")
BIAS_KEYS = ("future", "future+anchor")


def build_mask(layout: TokenLayout, videoclean: bool, rule: str = "literal",
               actions_read_future_touch: bool = True) -> torch.Tensor:
    """Boolean allowed-matrix (N_query, N_key): True where query q may read key k.

    actions_read_future_touch=False (tried, not the paper) keeps action queries off the
    noisy touch of their own block, so that an action is decided from the observed past and
    not read off the future touch that is denoised with it."""
    if rule not in VIDEOCLEAN_RULES:
        raise ValueError(f"videoclean rule must be one of {VIDEOCLEAN_RULES}, got {rule=}")
    g, b, c = layout.group, layout.block, layout.clean
    gq, gk, bq, bk, cq, ck = g[:, None], g[None, :], b[:, None], b[None, :], c[:, None], c[None, :]
    video_q, video_k = gq == VIDEO, gk == VIDEO
    touch_q = (gq == TACTILE_HISTORY) | (gq == FUTURE_TACTILE)
    touch_k = (gk == TACTILE_HISTORY) | (gk == FUTURE_TACTILE)
    action_k, state_k = gk == ACTION, gk == STATE

    clean_upto = ck & (bk <= bq)  # clean keys of blocks <= i
    past = ck & (bk < bq)  # clean keys of blocks < i
    own = ~ck & (bk == bq)  # noisy video and touch, action and state of block i
    # Video reads touch only without VideoClean (Eq. 10); the closed rule also keeps it off
    # the action keys, which carry touch from the second layer on.
    vt = not videoclean
    video_sees = video_k | (touch_k & vt)
    video_reads_action = vt or rule == "literal"

    clean_video = video_q & cq & clean_upto & video_sees
    clean_touch = touch_q & cq & clean_upto & (video_k | touch_k)
    own_video = video_sees | state_k | (action_k & video_reads_action)
    noisy_video = video_q & ~cq & ((past & video_sees) | (own & own_video))
    readers = (touch_q | (gq == ACTION)) & ~cq & (past | own)
    if not actions_read_future_touch:
        readers &= ~((gq == ACTION) & (gk == FUTURE_TACTILE))
    allowed = clean_video | clean_touch | noisy_video | readers
    return allowed | torch.eye(len(layout), dtype=torch.bool)


def bias_matrix(layout: TokenLayout, block_bias: torch.Tensor, latents_per_block: int,
                keys: str = "future") -> torch.Tensor:
    """Touch-aware bias B^tau (Eq. 13 / S8): (B, N, N), zero except action -> touch of its block.

    block_bias: (B, C) with b_c for blocks 1..C. An action query of block i receives b_i on the
    tactile keys of block i, its noisy future touch (`keys="future"`, Eq. 13 indexes the bias by
    the key's block). `"future+anchor"` also biases the clean touch at its anchor u_i, the
    newest clean latent frame it may read ((i - 1) L), which belongs to block i - 1.
    """
    if keys not in BIAS_KEYS:
        raise ValueError(f"bias keys must be one of {BIAS_KEYS}, got {keys=}")
    g, b, f = layout.group, layout.block, layout.frame
    is_action_q = (g == ACTION)[:, None]
    hit = (g == FUTURE_TACTILE)[None, :] & (b[None, :] == b[:, None])
    if keys == "future+anchor":
        hit = hit | ((g == TACTILE_HISTORY)[None, :]
                     & (f[None, :] == (b[:, None] - 1) * latents_per_block))
    hit = is_action_q & hit  # (N, N)
    per_query = block_bias.gather(1, (b - 1).clamp(min=0)[None].expand(block_bias.shape[0], -1))
    return hit[None] * per_query[:, :, None]  # (B, N, N)


def additive_mask(allowed: torch.Tensor, bias: torch.Tensor | None = None,
                  dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Allowed-matrix (N, N) and optional bias (B, N, N) -> SDPA float mask (B or 1, 1, N, N)."""
    mask = torch.zeros(allowed.shape, dtype=dtype, device=allowed.device)
    mask = mask.masked_fill(~allowed, float("-inf"))[None]
    if bias is not None:
        mask = mask + bias.to(dtype)
    return mask[:, None]


def attend(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, mask: torch.Tensor,
           backend: str = "sdpa") -> torch.Tensor:
    """q, k, v: (B, H, N, d); mask: additive (B or 1, 1, Nq, Nk) -> (B, H, Nq, d).

    `sdpa` is the reference path on every device. `flex` runs FlexAttention with the same
    additive mask as a score_mod (CUDA training; forward only on CPU) and must match it.
    """
    if backend == "sdpa":
        return F.scaled_dot_product_attention(q, k, v, attn_mask=mask.to(q.dtype))
    if backend == "flex":
        from torch.nn.attention.flex_attention import flex_attention

        table = mask.expand(q.shape[0], 1, -1, -1)[:, 0].to(q.dtype)  # (B, Nq, Nk)

        def score_mod(score, b, h, q_idx, kv_idx):
            return score + table[b, q_idx, kv_idx]

        return flex_attention(q, k, v, score_mod=score_mod)
    raise ValueError(f"attention backend must be 'sdpa' or 'flex', got {backend=}")
