"""German text to the animation's labels: gruut (its German lexicon and G2P model, offline; numbers expanded by
num2words) -> IPA phonemes -> CELEX DISC -> the label table's visemes, with the rest label at word boundaries and
pauses, as the recording's words were spoken (each word a sequence, rest around it).

`explain()` gives the chain word by word, for `facestudio animate --explain`.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from pipeline.errors import UserError
from stages.labels import LabelTable

# The IPA symbols gruut's German emits, to DISC (CELEX; the label table's alphabet). Affricates and diphthongs
# become two DISC phonemes, as CELEX writes them; the glottal stop has no mouth shape of its own and is dropped.
GRUUT_TO_DISC: dict[str, tuple[str, ...]] = {
    "t": ("t",), "n": ("n",), "ə": ("@",), "ʁ": ("r",), "s": ("s",), "ɛ": ("E",), "a": ("a",), "l": ("l",),
    "ɪ": ("I",), "m": ("m",), "d": ("d",), "f": ("f",), "ʔ": (), "eː": ("e",), "g": ("g",), "k": ("k",),
    "ɐ": ("r",), "iː": ("i",), "b": ("b",), "oː": ("o",), "ʊ": ("U",), "ʃ": ("S",), "p": ("p",), "z": ("z",),
    "v": ("v",), "ɔ": ("O",), "ŋ": ("N",), "ç": ("x",), "ɛː": ("E",), "h": ("h",), "uː": ("u",), "ʏ": ("Y",),
    "x": ("x",), "aː": ("a",), "yː": ("y",), "ɔʏ̯": ("O", "Y"), "p͡f": ("p", "f"), "œ": ("&",), "j": ("j",),
    "øː": ("&",), "t͡ʃ": ("t", "S"), "aɪ̯": ("a", "I"), "aʊ̯": ("a", "U"), "t͡s": ("t", "s"), "χ": ("x",),
    "ʒ": ("z",), "ãː": ("a",), "d͡ʒ": ("d", "z"), "ɛ̃ː": ("E",), "õː": ("o",), "i": ("i",), "o": ("o",),
    "u": ("u",), "e": ("e",), "y": ("y",), "ø": ("&",), "ɑ": ("a",),
}
# Entries of gruut-lang-de 2.0.1's lexicon that are wrong (checked against Duden and CELEX), in gruut's IPA.
LEXICON_FIXES: dict[str, list[str]] = {
    "schnee": ["ʃ", "n", "eː"],
    "wetter": ["v", "ɛ", "t", "ɐ"],
    "nebel": ["n", "eː", "b", "ə", "l"],
    "zeit": ["t͡s", "aɪ̯", "t"],
}
# Abbreviations gruut reads letter by letter; numbers, dates and ordinals it expands itself.
ABBREVIATIONS = {
    "z.B.": "zum Beispiel", "z. B.": "zum Beispiel", "d.h.": "das heißt", "d. h.": "das heißt", "usw.": "und so weiter",
    "bzw.": "beziehungsweise", "ca.": "circa", "u.a.": "unter anderem", "evtl.": "eventuell", "Nr.": "Nummer",
    "Dr.": "Doktor", "Str.": "Straße", "km/h": "Kilometer pro Stunde", "°C": "Grad Celsius", "%": "Prozent",
    "°": "Grad",
}


@dataclass(frozen=True)
class Word:
    text: str
    phonemes: tuple[str, ...]  # gruut's IPA
    disc: tuple[str, ...]
    visemes: tuple[str, ...]


def expand_abbreviations(text: str) -> str:
    for short in sorted(ABBREVIATIONS, key=len, reverse=True):
        pattern = re.escape(short) if not short[0].isalpha() else r"(?<!\w)" + re.escape(short)
        text = re.sub(pattern, " " + ABBREVIATIONS[short] + " ", text)
    return re.sub(r"\s+", " ", text).strip()


def words(text: str, table: LabelTable) -> list[Word]:
    """The spoken words of `text` with their phonemes and visemes (punctuation and pauses left out)."""
    import gruut

    if not text.strip():
        raise UserError("the text is empty")
    out: list[Word] = []
    p2v = table.phoneme_to_viseme
    for sentence in gruut.sentences(expand_abbreviations(text), lang="de"):
        for w in sentence:
            if w.is_break or not w.phonemes:
                continue
            phonemes = tuple(LEXICON_FIXES.get(w.text.lower(), w.phonemes))
            unknown = [p for p in phonemes if p not in GRUUT_TO_DISC]
            if unknown:
                raise UserError(f"{w.text!r}: gruut gave the phoneme {unknown[0]!r}, which has no DISC mapping "
                                "(stages/synthesis/text.py GRUUT_TO_DISC)")
            disc = tuple(d for p in phonemes for d in GRUUT_TO_DISC[p])
            visemes = tuple(p2v[d] for d in disc if d in p2v)
            if visemes:
                out.append(Word(w.text, phonemes, disc, visemes))
    if not out:
        raise UserError(f"the text {text!r} yields no phonemes")
    return out


def labels_of(spoken: list[Word], rest: str) -> list[str]:
    """The label sequence: rest, the first word's visemes, rest, the next word's, ..., rest."""
    out = [rest]
    for w in spoken:
        out += [*w.visemes, rest]
    return out
