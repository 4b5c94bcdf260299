"""The seed's five unit inventories, as rules over the articulatory features of :mod:`torchlip.units.phones`.

``2vis`` (2)
    ``closed``: bilabials (p b m) and silence (lips at rest); ``open``: everything else.
``sVis`` (6)
    vowels by height/backness: ``V_open`` (low vowels, and diphthongs with a low onset), ``V_front``
    (non-low front and central vowels), ``V_back`` (non-low back vowels, all rounded);
    consonants: ``C_bilabial`` (p b m, and silence), ``C_labiodental`` (f v pf), ``C_other``.
``pbVis`` (9 + rest)
    Preston Blair: ``AI`` (low and central vowels, open-onset diphthongs), ``E`` (non-low front vowels,
    rhotic central vowels), ``O`` (mid/low rounded vowels), ``U`` (high rounded vowels),
    ``etc`` (consonants not below), ``L`` (laterals), ``WQ`` (labial-velar w), ``MBP`` (bilabials),
    ``FV`` (labiodentals), ``rest`` (silence).
``eVis`` (19)
    5 diphthong classes by onset and offglide — ``D_aI`` (low onset, front glide: aI ai AY),
    ``D_aU`` (low onset, back glide: aU au AW), ``D_eI`` (front onset: ei EY and the centring i@ e@),
    ``D_OI`` (rounded onset, front glide: OY oi), ``D_oU`` (mid onset, back glide: OW ou, and u@);
    4 vowel classes — ``V_spread`` (high front unrounded), ``V_mid`` (mid front/central unrounded),
    ``V_open`` (low), ``V_round`` (rounded, front rounded included);
    10 consonant classes by place — ``C_bilabial`` (and silence), ``C_labiodental``, ``C_dental``,
    ``C_alveolar`` (stops and nasals), ``C_sibilant`` (alveolar fricatives/affricates),
    ``C_postalveolar`` (sh zh ch jh: protruded), ``C_dorsal`` (palatal, velar, uvular, glottal; j/y),
    ``C_lateral``, ``C_rhotic``, ``C_labialvelar`` (w).
``phone``
    the phone itself (canonical name of the phone set).
"""

from __future__ import annotations

from typing import Callable, Sequence, Union

import torch

from torchlip.units.phones import Phone, PhoneSet, get_phone_set

__all__ = ["Inventory", "INVENTORIES", "get_inventory", "to_units", "unit_indices"]


def _two_vis(p: Phone) -> str:
    return "closed" if p.is_silence or p.place == "bilabial" else "open"


def _s_vis(p: Phone) -> str:
    if p.is_silence or p.place == "bilabial":
        return "C_bilabial"
    if p.is_vowel:
        if p.height == "low":
            return "V_open"
        return "V_back" if p.backness == "back" else "V_front"
    if p.place == "labiodental":
        return "C_labiodental"
    return "C_other"


def _pb_vis(p: Phone) -> str:
    if p.is_silence:
        return "rest"
    if p.is_vowel:
        if p.rounded and p.height == "high":
            return "U"
        if p.rounded:
            return "O"
        if p.height == "low" or (p.backness == "central" and not p.rhotic) or p.backness == "back":
            return "AI"
        return "E"
    if p.place == "bilabial":
        return "MBP"
    if p.place == "labiodental":
        return "FV"
    if p.manner == "lateral":
        return "L"
    if p.place == "labial-velar":
        return "WQ"
    return "etc"


def _e_vis(p: Phone) -> str:
    if p.is_silence:
        return "C_bilabial"
    if p.is_vowel:
        if p.diphthong:
            if p.offglide == "central":
                return "D_oU" if p.rounded else "D_eI"
            if p.height == "low":
                return "D_aI" if p.offglide == "front" else "D_aU"
            if p.rounded and p.offglide == "front":
                return "D_OI"
            if p.offglide == "back":
                return "D_oU"
            return "D_eI"
        if p.rounded:
            return "V_round"
        if p.height == "low":
            return "V_open"
        if p.height == "high" and p.backness == "front":
            return "V_spread"
        return "V_mid"
    if p.manner == "lateral":
        return "C_lateral"
    if p.manner == "rhotic":
        return "C_rhotic"
    place = {
        "bilabial": "C_bilabial", "labiodental": "C_labiodental", "dental": "C_dental",
        "postalveolar": "C_postalveolar", "labial-velar": "C_labialvelar",
        "palatal": "C_dorsal", "velar": "C_dorsal", "uvular": "C_dorsal", "glottal": "C_dorsal",
    }
    if p.place == "alveolar":
        return "C_sibilant" if p.manner in ("fricative", "affricate") else "C_alveolar"
    return place[p.place]


class Inventory:
    """A unit inventory: ordered ``classes`` and a rule ``Phone -> class``."""

    def __init__(self, name: str, classes: Sequence[str], rule: Callable[[Phone], str]):
        self.name = name
        self.classes = tuple(classes)
        self.rule = rule
        self._index = {c: i for i, c in enumerate(self.classes)}

    def __len__(self) -> int:
        return len(self.classes)

    def __repr__(self) -> str:
        return f"Inventory({self.name!r}, {len(self)} classes)"

    def unit(self, phone: Union[str, Phone], phone_set: Union[str, PhoneSet] = "arpabet") -> str:
        p = phone if isinstance(phone, Phone) else get_phone_set(phone_set).lookup(phone)
        u = self.rule(p)
        if u not in self._index:
            raise AssertionError(f"{self.name}: rule gave {u!r}, not a class")
        return u

    def index(self, unit: str) -> int:
        return self._index[unit]


_PHONE_RULE = lambda p: p.name

INVENTORIES = {
    "2vis": Inventory("2vis", ["closed", "open"], _two_vis),
    "sVis": Inventory("sVis", ["V_open", "V_front", "V_back", "C_bilabial", "C_labiodental", "C_other"], _s_vis),
    "pbVis": Inventory("pbVis", ["AI", "E", "O", "U", "etc", "L", "WQ", "MBP", "FV", "rest"], _pb_vis),
    "eVis": Inventory(
        "eVis",
        ["D_aI", "D_aU", "D_eI", "D_OI", "D_oU", "V_spread", "V_mid", "V_open", "V_round",
         "C_bilabial", "C_labiodental", "C_dental", "C_alveolar", "C_sibilant", "C_postalveolar", "C_dorsal",
         "C_lateral", "C_rhotic", "C_labialvelar"],
        _e_vis,
    ),
}


def get_inventory(name: str, phone_set: Union[str, PhoneSet] = "arpabet") -> Inventory:
    """One of ``2vis``, ``sVis``, ``pbVis``, ``eVis`` or ``phone`` (the phones of ``phone_set``)."""
    if name == "phone":
        ps = get_phone_set(phone_set)
        return Inventory("phone", ps.names(), _PHONE_RULE)
    if name not in INVENTORIES:
        raise ValueError(f"unknown inventory {name!r}; expected one of {sorted(INVENTORIES) + ['phone']}")
    return INVENTORIES[name]


def to_units(labels: Sequence[str], inventory: str, phone_set: Union[str, PhoneSet] = "arpabet") -> list[str]:
    """Map phone labels to units of ``inventory`` (unknown phones raise :class:`UnknownPhoneError`)."""
    inv = get_inventory(inventory, phone_set)
    ps = get_phone_set(phone_set)
    return [inv.unit(ps.lookup(l)) for l in labels]


def unit_indices(labels: Sequence[str], inventory: str, phone_set: Union[str, PhoneSet] = "arpabet") -> torch.Tensor:
    """``(N,)`` long class indices of :func:`to_units`."""
    inv = get_inventory(inventory, phone_set)
    return torch.tensor([inv.index(u) for u in to_units(labels, inventory, phone_set)], dtype=torch.long)
