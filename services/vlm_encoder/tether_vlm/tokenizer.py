"""Tokenizers for the backbone: a byte-level one built locally (tiny preset, no vocab files
needed) or the checkpoint's own tokenizer (full preset)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

# Qwen2-VL special tokens, in Qwen's order, so that the byte-level ids keep Qwen's layout.
SPECIAL_TOKENS = (
    "<|endoftext|>", "<|im_start|>", "<|im_end|>", "<|object_ref_start|>", "<|object_ref_end|>",
    "<|box_start|>", "<|box_end|>", "<|quad_start|>", "<|quad_end|>", "<|vision_start|>",
    "<|vision_end|>", "<|vision_pad|>", "<|image_pad|>", "<|video_pad|>", "<tool_call>",
    "</tool_call>", "<|fim_prefix|>", "<|fim_middle|>", "<|fim_suffix|>", "<|fim_pad|>",
    "<|repo_name|>", "<|file_sep|>",
)


@dataclass(frozen=True)
class SpecialIds:
    im_start: int
    im_end: int
    vision_start: int
    vision_end: int
    image_pad: int
    video_pad: int
    pad: int


class Tokenizer:
    """Text -> ids plus the special ids the prompt builder needs."""

    def __init__(self, hf_tokenizer) -> None:
        self._tok = hf_tokenizer
        ids = {t: hf_tokenizer.convert_tokens_to_ids(t) for t in SPECIAL_TOKENS[:14]}
        self.special = SpecialIds(
            im_start=ids["<|im_start|>"], im_end=ids["<|im_end|>"],
            vision_start=ids["<|vision_start|>"], vision_end=ids["<|vision_end|>"],
            image_pad=ids["<|image_pad|>"], video_pad=ids["<|video_pad|>"],
            pad=ids["<|endoftext|>"])
        self.vocab_size = len(hf_tokenizer)

    def encode(self, text: str) -> list[int]:
        return list(self._tok.encode(text, add_special_tokens=False))

    def save(self, directory: Path) -> None:
        self._tok.save_pretrained(str(directory))

    @classmethod
    def byte_level(cls) -> "Tokenizer":
        """256 byte symbols + 22 specials = 278 ids; no merges, so no vocabulary file is needed."""
        from tokenizers import Tokenizer as RawTokenizer, decoders, models, pre_tokenizers
        from transformers import PreTrainedTokenizerFast

        alphabet = pre_tokenizers.ByteLevel.alphabet()
        # Order by byte value so that id == byte (easy to reason about in tests).
        byte_to_char = _bytes_to_unicode()
        vocab = {byte_to_char[b]: b for b in range(256)}
        assert set(vocab) == set(alphabet)
        raw = RawTokenizer(models.BPE(vocab=vocab, merges=[]))
        raw.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False)
        raw.decoder = decoders.ByteLevel()
        raw.add_special_tokens(list(SPECIAL_TOKENS))
        fast = PreTrainedTokenizerFast(tokenizer_object=raw, eos_token="<|im_end|>",
                                       pad_token="<|endoftext|>")
        return cls(fast)

    @classmethod
    def from_dir(cls, directory: Path) -> "Tokenizer":
        from transformers import AutoTokenizer

        d = Path(directory)
        if not ((d / "tokenizer.json").exists() or (d / "tokenizer_config.json").exists()):
            # AutoTokenizer would otherwise build a default one that silently mismatches.
            raise FileNotFoundError(f"{d}: no tokenizer.json / tokenizer_config.json")
        return cls(AutoTokenizer.from_pretrained(str(d), local_files_only=True))


def _bytes_to_unicode() -> dict[int, str]:
    """GPT-2's reversible byte -> printable-character map (what ByteLevel pre-tokenizes to)."""
    bs = list(range(ord("!"), ord("~") + 1)) + list(range(ord("¡"), ord("¬") + 1)) + \
        list(range(ord("®"), ord("ÿ") + 1))
    cs = bs[:]
    n = 0
    for b in range(256):
        if b not in bs:
            bs.append(b)
            cs.append(256 + n)
            n += 1
    return dict(zip(bs, (chr(c) for c in cs)))
