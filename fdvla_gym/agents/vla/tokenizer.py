"""Tokenizer of the instruction: the checkpoint's own when local files exist, else ByT5 (no files)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from fdvla_gym.agents.vla.config import VLAConfig


def make_tokenizer(cfg: VLAConfig) -> Any:
    """A transformers tokenizer. ``tokenizer_path`` (or ``pretrained_path`` holding tokenizer files)
    is loaded with ``AutoTokenizer.from_pretrained(local_files_only=True)``; otherwise the byte-level
    ``ByT5Tokenizer()`` stands in (needs no files, 384 ids)."""
    path = cfg.tokenizer_path
    if path is None and cfg.pretrained_path:
        p = Path(cfg.pretrained_path)
        if any(
            (p / f).exists() for f in ("tokenizer.json", "tokenizer_config.json", "tokenizer.model")
        ):
            path = str(p)
    if path is not None:
        from transformers import AutoTokenizer

        tok = AutoTokenizer.from_pretrained(path, local_files_only=True)
    else:
        from transformers import ByT5Tokenizer

        tok = ByT5Tokenizer()
    if len(tok) > cfg.vocab_size:
        raise ValueError(
            f"tokenizer has {len(tok)} ids but the VLM's vocab_size is {cfg.vocab_size}; "
            "set vocab_size or tokenizer_path consistently"
        )
    if tok.pad_token_id is None:
        tok.pad_token = tok.eos_token
    return tok


class InstructionEncoder:
    """Tokenises instructions to fixed length, caching each distinct string."""

    def __init__(self, tokenizer: Any, max_length: int) -> None:
        self.tokenizer = tokenizer
        self.max_length = max_length
        self._cache: dict[str, tuple[torch.Tensor, torch.Tensor]] = {}

    def __call__(self, texts: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        """texts: B strings -> ids (B, L) int64, mask (B, L) bool (L = max_length)."""
        ids, masks = [], []
        for text in texts:
            if text not in self._cache:
                if len(self._cache) > 4096:
                    self._cache.clear()
                enc = self.tokenizer(
                    text if text.endswith("\n") else text + "\n",
                    padding="max_length",
                    max_length=self.max_length,
                    truncation=True,
                    return_tensors="pt",
                )
                self._cache[text] = (enc["input_ids"][0].long(), enc["attention_mask"][0].bool())
            i, m = self._cache[text]
            ids.append(i)
            masks.append(m)
        return torch.stack(ids), torch.stack(masks)
