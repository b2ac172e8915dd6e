"""The label table (datasets/visemes.yaml): phonemes to the paper's 13 visemes, and the 6 expressions."""

from __future__ import annotations

import difflib
from dataclasses import dataclass
from pathlib import Path

import yaml

from pipeline.errors import UserError


@dataclass(frozen=True)
class LabelTable:
    visemes: dict[str, tuple[str, ...]]  # viseme -> DISC phonemes
    expressions: tuple[str, ...]
    sampa: dict[str, str]
    ipa: dict[str, str]

    @property
    def labels(self) -> list[str]:
        """All label names in id order: visemes, then expressions as `<name>`."""
        return list(self.visemes) + [f"<{e}>" for e in self.expressions]

    def label_id(self, label: str) -> int:
        return self.labels.index(label)

    @property
    def phoneme_to_viseme(self) -> dict[str, str]:
        return {p: v for v, phonemes in self.visemes.items() for p in phonemes}

    def to_disc(self, symbol: str, alphabet: str = "disc") -> str:
        if alphabet == "sampa":
            return self.sampa.get(symbol, symbol)
        if alphabet == "ipa":
            return self.ipa.get(symbol, symbol)
        return symbol

    def map_label(self, text: str, alphabet: str = "disc") -> str | None:
        """A phoneme, viseme or expression label to its table label (`A`, `<smile>`), or None when unknown.

        Phonemes come first: DISC `S` is the phoneme of viseme `$`, not the viseme `S`.
        """
        t = text.strip()
        bare = t[1:-1] if t.startswith("<") and t.endswith(">") else t
        if bare.lower() in self.expressions:
            return f"<{bare.lower()}>"
        viseme = self.phoneme_to_viseme.get(self.to_disc(t, alphabet))
        return viseme if viseme is not None else (t if t in self.visemes else None)

    def closest(self, text: str) -> str | None:
        known = list(self.phoneme_to_viseme) + list(self.visemes) + [f"<{e}>" for e in self.expressions]
        match = difflib.get_close_matches(text.strip(), known, n=1, cutoff=0.4)
        return match[0] if match else None


def load_label_table(path: Path) -> LabelTable:
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (OSError, yaml.YAMLError) as exc:
        raise UserError(f"{path}: cannot read the label table: {exc}") from None
    if not isinstance(data, dict) or "visemes" not in data or "expressions" not in data:
        raise UserError(f"{path}: a label table needs 'visemes' and 'expressions'")
    visemes = {str(v): tuple(str(p) for p in ps) for v, ps in data["visemes"].items()}
    seen: dict[str, str] = {}
    for v, ps in visemes.items():
        for p in ps:
            if p in seen:
                raise UserError(f"{path}: phoneme {p!r} maps to both {seen[p]!r} and {v!r}")
            seen[p] = v
    return LabelTable(visemes, tuple(str(e) for e in data["expressions"]),
                      {str(k): str(v) for k, v in (data.get("sampa") or {}).items()},
                      {str(k): str(v) for k, v in (data.get("ipa") or {}).items()})
