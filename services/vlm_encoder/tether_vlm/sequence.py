"""The token layout of one VLM request, shared by the serving encoder and batched training.

Two layouts (`VlmConfig.text_first`):
- images first (Qwen-VL's chat order, the default): `<|im_start|>user\\n`, one
  `<|vision_start|><|image_pad|>*n<|vision_end|>` per image (history frames, then the current
  views), the prompt text, the history tokens, `<|im_end|>\\n<|im_start|>assistant\\n`.
- text first: the prompt text and the history tokens come before the images. Both Qwen3.5
  layer kinds are causal, so only here can a visual token read the instruction: every patch
  of a cube can learn whether it is the cube the instruction names, instead of leaving that
  binding to the action expert, which reads visual and language tokens in separate blocks.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Sequence:
    ids: list[int]
    types: list[int]      # 1 at image-pad positions, 0 elsewhere (mm_token_type_ids)
    history_start: int    # first of the history-token placeholders (their embeddings replaced)


def request_sequence(cfg, tokenizer, n_images: int, text: str, n_history_tokens: int) -> Sequence:
    """Ids and mm types of a request with `n_images` images (history frames included) and the
    rendered prompt `text`; `n_history_tokens` pad-id placeholders hold the history tokens."""
    sp = tokenizer.special
    ids = [sp.im_start] + tokenizer.encode("user\n")
    types = [0] * len(ids)

    def add_text() -> int:
        body = tokenizer.encode(text + "\n" if cfg.text_first else text)
        ids.extend(body)
        start = len(ids)
        ids.extend([sp.pad] * n_history_tokens)
        types.extend([0] * (len(body) + n_history_tokens))
        return start

    start = add_text() if cfg.text_first else -1
    n_tok = cfg.tokens_per_view
    for _ in range(n_images):
        ids.extend([sp.vision_start] + [sp.image_pad] * n_tok + [sp.vision_end])
        types.extend([0] + [1] * n_tok + [0])
    if not cfg.text_first:
        start = add_text()
    tail = [sp.im_end] + tokenizer.encode("\n") + [sp.im_start] + tokenizer.encode("assistant\n")
    ids.extend(tail)
    types.extend([0] * len(tail))
    return Sequence(ids, types, start)
