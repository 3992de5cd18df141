"""CLIP's byte-level BPE tokenizer (Radford et al. 2021), without torch.

Text is cleaned as CLIP cleans it (ftfy, HTML unescaped twice, whitespace collapsed, lower
case), split by CLIP's pattern (contractions, letter runs, single digits, other symbol runs),
each piece's UTF-8 bytes mapped to printable characters and merged by the ranked merges of the
BPE vocabulary file; a prompt becomes [start] + tokens + [end], truncated to the context length
with the end token kept last, and zero-padded (token id 0 is the fill, as CLIP's).

The vocabulary file (`bpe_simple_vocab_16e6.txt.gz`, 48,894 merges) ships with CLIP and with
open_clip; this project ships no copy: pass its path, or leave it empty to use the copy of an
installed open_clip / clip package (found without importing them).
"""
from __future__ import annotations

import functools
import gzip
import html
import importlib.util
from pathlib import Path

import numpy as np

from ..common.errors import ExpectedError

VOCAB_FILE = "bpe_simple_vocab_16e6.txt.gz"
NUM_MERGES = 49152 - 256 - 2
SPECIAL = ("<start_of_text>", "<end_of_text>")
CONTEXT = 77


class TokenizerError(ExpectedError, ValueError):
    pass


def _byte_chars() -> dict[int, str]:
    """Every byte -> a printable unicode character: the printable Latin-1 bytes map to themselves
    and come first (the vocabulary's order), the other bytes to 256, 257, ... in byte order."""
    keep = list(range(ord("!"), ord("~") + 1)) + list(range(ord("¡"), ord("¬") + 1)) + list(range(ord("®"), ord("ÿ") + 1))
    chars = {b: chr(b) for b in keep}
    for extra, b in enumerate(b for b in range(256) if b not in chars):
        chars[b] = chr(256 + extra)
    return chars


def default_vocab_path() -> Path:
    for pkg in ("open_clip", "clip"):
        spec = importlib.util.find_spec(pkg)
        for loc in (spec.submodule_search_locations or []) if spec else []:
            p = Path(loc) / VOCAB_FILE
            if p.is_file():
                return p
    raise TokenizerError(f"no CLIP BPE vocabulary: set zeroshot.bpe_vocab to the path of {VOCAB_FILE} (it ships with "
                         "OpenAI's clip and with open_clip_torch), or install either package")


class ClipTokenizer:
    def __init__(self, vocab_path: str | Path | None = None, context: int = CONTEXT):
        import regex  # CLIP's split pattern needs unicode classes (\p{L}, \p{N}) that `re` lacks

        path = Path(vocab_path) if vocab_path else default_vocab_path()
        try:
            lines = gzip.open(path).read().decode("utf-8").split("\n")
        except (OSError, EOFError, UnicodeDecodeError) as e:
            raise TokenizerError(f"{path}: not a readable gzipped BPE vocabulary ({e})") from None
        merges = [tuple(m.split()) for m in lines[1:NUM_MERGES + 1]]
        if len(merges) != NUM_MERGES or any(len(m) != 2 for m in merges):
            raise TokenizerError(f"{path}: expected {NUM_MERGES} merges of two symbols after the version line")
        self.byte_chars = _byte_chars()
        base = list(self.byte_chars.values())
        vocab = base + [c + "</w>" for c in base] + ["".join(m) for m in merges] + list(SPECIAL)
        self.encoder = {t: i for i, t in enumerate(vocab)}
        self.ranks = {m: i for i, m in enumerate(merges)}
        self.sot, self.eot = self.encoder[SPECIAL[0]], self.encoder[SPECIAL[1]]
        self.context = int(context)
        self.pattern = regex.compile("|".join(regex.escape(t) for t in SPECIAL)
                                     + r"""|'s|'t|'re|'ve|'m|'ll|'d|[\p{L}]+|[\p{N}]|[^\s\p{L}\p{N}]+""", regex.IGNORECASE)
        self._bpe = functools.lru_cache(maxsize=65536)(self._merge)

    @staticmethod
    def clean(text: str) -> str:
        import ftfy

        text = html.unescape(html.unescape(ftfy.fix_text(text))).strip()
        return " ".join(text.split()).lower()

    def _merge(self, piece: str) -> tuple:
        if piece in SPECIAL:
            return (piece,)
        word = tuple(piece[:-1]) + (piece[-1] + "</w>",)
        while len(word) > 1:
            pairs = set(zip(word[:-1], word[1:]))
            best = min(pairs, key=lambda p: self.ranks.get(p, float("inf")))
            if best not in self.ranks:
                break
            merged, i = [], 0
            while i < len(word):
                if i < len(word) - 1 and (word[i], word[i + 1]) == best:
                    merged.append(word[i] + word[i + 1])
                    i += 2
                else:
                    merged.append(word[i])
                    i += 1
            word = tuple(merged)
        return word

    def encode(self, text: str) -> list[int]:
        ids = []
        for piece in self.pattern.findall(self.clean(text)):
            chars = "".join(self.byte_chars[b] for b in piece.encode("utf-8"))
            ids.extend(self.encoder[t] for t in self._bpe(chars))
        return ids

    def __call__(self, texts) -> np.ndarray:
        """(len(texts), context) int32 token ids."""
        texts = [texts] if isinstance(texts, str) else list(texts)
        out = np.zeros((len(texts), self.context), np.int32)
        for r, t in enumerate(texts):
            ids = [self.sot] + self.encode(t) + [self.eot]
            if len(ids) > self.context:
                ids = ids[:self.context - 1] + [self.eot]
            out[r, :len(ids)] = ids
        return out
