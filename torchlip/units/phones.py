"""Phone sets with articulatory features: ARPAbet (CMU), MOCHA/Edinburgh (MRPA-style), German SAMPA.

Every phone carries the features the viseme rules (:mod:`torchlip.units.visemes`) and the Rhubarb/OVR
maps (:mod:`torchlip.units.maps`) are written over:

* ``kind``: ``vowel``, ``consonant`` or ``silence``;
* consonants: ``place`` (bilabial, labiodental, dental, alveolar, postalveolar, palatal, velar, uvular,
  glottal, labial-velar) and ``manner`` (plosive, nasal, fricative, affricate, approximant, lateral, rhotic);
* vowels: ``height`` (high, mid, low) and ``backness`` (front, central, back) of the nucleus (the onset for
  diphthongs), ``rounded``, ``diphthong`` with its ``offglide`` (front, back, central), ``rhotic``;
* ``voiced``.

:meth:`PhoneSet.lookup` normalises labels (ARPAbet stress digits, case) and raises
:class:`UnknownPhoneError` for anything not in the set, never mapping it silently to silence.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Iterable, Optional

__all__ = ["Phone", "PhoneSet", "UnknownPhoneError", "ARPABET", "MOCHA", "SAMPA_DE", "PHONE_SETS", "get_phone_set"]


class UnknownPhoneError(KeyError, ValueError):
    """A label that is not a phone of the set."""

    def __str__(self):
        return str(self.args[0]) if self.args else "unknown phone"


@dataclass(frozen=True)
class Phone:
    name: str
    kind: str  # vowel | consonant | silence
    place: str = ""
    manner: str = ""
    voiced: bool = False
    height: str = ""
    backness: str = ""
    rounded: bool = False
    diphthong: bool = False
    offglide: str = ""
    rhotic: bool = False

    @property
    def is_vowel(self) -> bool:
        return self.kind == "vowel"

    @property
    def is_silence(self) -> bool:
        return self.kind == "silence"


def _v(name, height, backness, rounded=False, offglide="", rhotic=False):
    return Phone(name, "vowel", voiced=True, height=height, backness=backness, rounded=rounded,
                 diphthong=bool(offglide), offglide=offglide, rhotic=rhotic)


def _c(name, place, manner, voiced=False, rounded=False):
    return Phone(name, "consonant", place=place, manner=manner, voiced=voiced, rounded=rounded)


def _s(name):
    return Phone(name, "silence")


class PhoneSet:
    """Named phones with aliases; ``ps[label]`` / :meth:`lookup` return a :class:`Phone`."""

    def __init__(self, name: str, phones: Iterable[Phone], aliases: Optional[dict] = None, strip_stress: bool = False,
                 case_sensitive: bool = True):
        self.name = name
        self.phones = {p.name: p for p in phones}
        self.aliases = dict(aliases or {})
        self.strip_stress = strip_stress
        self.case_sensitive = case_sensitive
        if not case_sensitive:
            self._folded = {k.lower(): k for k in list(self.phones) + list(self.aliases)}

    def __contains__(self, label: str) -> bool:
        try:
            self.lookup(label)
            return True
        except UnknownPhoneError:
            return False

    def __iter__(self):
        return iter(self.phones.values())

    def __len__(self) -> int:
        return len(self.phones)

    def __getitem__(self, label: str) -> Phone:
        return self.lookup(label)

    def normalize(self, label: str) -> str:
        """Canonical phone name for ``label`` (stress digits stripped, aliases resolved)."""
        s = label.strip()
        if self.strip_stress:
            s = re.sub(r"[012]$", "", s)
        if not self.case_sensitive:
            s = self._folded.get(s.lower(), s)
        s = self.aliases.get(s, s)
        if s not in self.phones:
            raise UnknownPhoneError(f"{label!r} is not a phone of {self.name}")
        return s

    def lookup(self, label: str) -> Phone:
        return self.phones[self.normalize(label)]

    def names(self, kind: Optional[str] = None) -> list[str]:
        return [p.name for p in self.phones.values() if kind is None or p.kind == kind]


ARPABET = PhoneSet(
    "arpabet",
    [
        _v("AA", "low", "back"), _v("AE", "low", "front"), _v("AH", "mid", "central"),
        _v("AO", "mid", "back", rounded=True), _v("AW", "low", "central", offglide="back"),
        _v("AY", "low", "central", offglide="front"), _v("EH", "mid", "front"),
        _v("ER", "mid", "central", rhotic=True), _v("EY", "mid", "front", offglide="front"),
        _v("IH", "high", "front"), _v("IY", "high", "front"), _v("OW", "mid", "back", rounded=True, offglide="back"),
        _v("OY", "mid", "back", rounded=True, offglide="front"), _v("UH", "high", "back", rounded=True),
        _v("UW", "high", "back", rounded=True),
        _c("P", "bilabial", "plosive"), _c("B", "bilabial", "plosive", True), _c("M", "bilabial", "nasal", True),
        _c("F", "labiodental", "fricative"), _c("V", "labiodental", "fricative", True),
        _c("TH", "dental", "fricative"), _c("DH", "dental", "fricative", True),
        _c("T", "alveolar", "plosive"), _c("D", "alveolar", "plosive", True), _c("N", "alveolar", "nasal", True),
        _c("S", "alveolar", "fricative"), _c("Z", "alveolar", "fricative", True),
        _c("L", "alveolar", "lateral", True), _c("R", "postalveolar", "rhotic", True, rounded=True),
        _c("SH", "postalveolar", "fricative", rounded=True), _c("ZH", "postalveolar", "fricative", True, rounded=True),
        _c("CH", "postalveolar", "affricate", rounded=True), _c("JH", "postalveolar", "affricate", True, rounded=True),
        _c("Y", "palatal", "approximant", True), _c("K", "velar", "plosive"), _c("G", "velar", "plosive", True),
        _c("NG", "velar", "nasal", True), _c("HH", "glottal", "fricative"),
        _c("W", "labial-velar", "approximant", True, rounded=True),
        _s("sil"),
    ],
    aliases={"SIL": "sil", "sp": "sil", "SP": "sil", "pau": "sil", "PAU": "sil", "spn": "sil", "": "sil",
             "h#": "sil", "AX": "AH", "IX": "IH", "AXR": "ER", "DX": "D", "NX": "N", "EL": "L", "EM": "M", "EN": "N"},
    strip_stress=True,
    case_sensitive=False,
)

MOCHA = PhoneSet(
    "mocha",
    [
        _v("i", "high", "front"), _v("ii", "high", "front"), _v("e", "mid", "front"), _v("a", "low", "front"),
        _v("aa", "low", "back"), _v("o", "low", "back", rounded=True), _v("oo", "mid", "back", rounded=True),
        _v("u", "high", "back", rounded=True), _v("uu", "high", "back", rounded=True), _v("uh", "mid", "central"),
        _v("@", "mid", "central"), _v("@@", "mid", "central"),
        _v("ei", "mid", "front", offglide="front"), _v("ai", "low", "central", offglide="front"),
        _v("oi", "mid", "back", rounded=True, offglide="front"), _v("ou", "mid", "central", offglide="back"),
        _v("au", "low", "central", offglide="back"), _v("i@", "high", "front", offglide="central"),
        _v("e@", "mid", "front", offglide="central"), _v("u@", "high", "back", rounded=True, offglide="central"),
        _c("p", "bilabial", "plosive"), _c("b", "bilabial", "plosive", True), _c("m", "bilabial", "nasal", True),
        _c("f", "labiodental", "fricative"), _c("v", "labiodental", "fricative", True),
        _c("th", "dental", "fricative"), _c("dh", "dental", "fricative", True),
        _c("t", "alveolar", "plosive"), _c("d", "alveolar", "plosive", True), _c("n", "alveolar", "nasal", True),
        _c("s", "alveolar", "fricative"), _c("z", "alveolar", "fricative", True),
        _c("l", "alveolar", "lateral", True), _c("r", "postalveolar", "rhotic", True, rounded=True),
        _c("sh", "postalveolar", "fricative", rounded=True), _c("zh", "postalveolar", "fricative", True, rounded=True),
        _c("ch", "postalveolar", "affricate", rounded=True), _c("jh", "postalveolar", "affricate", True, rounded=True),
        _c("y", "palatal", "approximant", True), _c("k", "velar", "plosive"), _c("g", "velar", "plosive", True),
        _c("ng", "velar", "nasal", True), _c("h", "glottal", "fricative"),
        _c("w", "labial-velar", "approximant", True, rounded=True),
        _s("sil"), _s("breath"),
    ],
    aliases={"iy": "ii", "uw": "uu", "j": "y", "#": "sil", "": "sil", "sp": "sil"},
)

SAMPA_DE = PhoneSet(
    "sampa-de",
    [
        _v("a", "low", "central"), _v("a:", "low", "central"), _v("e:", "mid", "front"), _v("E", "mid", "front"),
        _v("E:", "mid", "front"), _v("i:", "high", "front"), _v("I", "high", "front"),
        _v("o:", "mid", "back", rounded=True), _v("O", "mid", "back", rounded=True),
        _v("u:", "high", "back", rounded=True), _v("U", "high", "back", rounded=True),
        _v("y:", "high", "front", rounded=True), _v("Y", "high", "front", rounded=True),
        _v("2:", "mid", "front", rounded=True), _v("9", "mid", "front", rounded=True),
        _v("@", "mid", "central"), _v("6", "low", "central"),
        _v("aI", "low", "central", offglide="front"), _v("aU", "low", "central", offglide="back"),
        _v("OY", "mid", "back", rounded=True, offglide="front"),
        _c("p", "bilabial", "plosive"), _c("b", "bilabial", "plosive", True), _c("m", "bilabial", "nasal", True),
        _c("f", "labiodental", "fricative"), _c("v", "labiodental", "fricative", True),
        _c("pf", "labiodental", "affricate"),
        _c("t", "alveolar", "plosive"), _c("d", "alveolar", "plosive", True), _c("n", "alveolar", "nasal", True),
        _c("s", "alveolar", "fricative"), _c("z", "alveolar", "fricative", True), _c("ts", "alveolar", "affricate"),
        _c("l", "alveolar", "lateral", True),
        _c("S", "postalveolar", "fricative", rounded=True), _c("Z", "postalveolar", "fricative", True, rounded=True),
        _c("tS", "postalveolar", "affricate", rounded=True), _c("dZ", "postalveolar", "affricate", True, rounded=True),
        _c("C", "palatal", "fricative"), _c("j", "palatal", "approximant", True),
        _c("k", "velar", "plosive"), _c("g", "velar", "plosive", True), _c("N", "velar", "nasal", True),
        _c("x", "velar", "fricative"), _c("R", "uvular", "rhotic", True), _c("r", "alveolar", "rhotic", True),
        _c("h", "glottal", "fricative"), _c("?", "glottal", "plosive"),
        _s("_"),
    ],
    aliases={"": "_", "sil": "_", "#": "_"},
)

PHONE_SETS = {"arpabet": ARPABET, "cmu": ARPABET, "mocha": MOCHA, "edinburgh": MOCHA, "sampa-de": SAMPA_DE,
              "sampa": SAMPA_DE}


def get_phone_set(name) -> PhoneSet:
    if isinstance(name, PhoneSet):
        return name
    try:
        return PHONE_SETS[str(name).lower()]
    except KeyError:
        raise ValueError(f"unknown phone set {name!r}; expected one of {sorted(PHONE_SETS)}") from None
