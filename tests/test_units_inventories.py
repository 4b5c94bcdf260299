import pytest
import torch

from torchlip.units import (
    ARPABET,
    INVENTORIES,
    MOCHA,
    OVR_VISEMES,
    RHUBARB_SHAPES,
    SAMPA_DE,
    UnknownPhoneError,
    get_inventory,
    parse_triphone,
    to_ovr,
    to_rhubarb,
    to_units,
    triphones,
    unit_indices,
)

SIZES = {"2vis": 2, "sVis": 6, "pbVis": 10, "eVis": 19}


@pytest.mark.parametrize("ps", [ARPABET, MOCHA], ids=lambda p: p.name)
@pytest.mark.parametrize("inv", sorted(SIZES))
def test_inventories_are_complete_partitions(ps, inv):
    """Every phone maps to exactly one class and every class is used by English phone sets."""
    I = get_inventory(inv)
    assert len(I) == SIZES[inv]
    used = {I.unit(p) for p in ps}
    assert used == set(I.classes)


def test_articulatory_features_are_consistent():
    for ps in (ARPABET, MOCHA, SAMPA_DE):
        for p in ps:
            if p.is_vowel:
                assert p.height in ("high", "mid", "low") and p.backness in ("front", "central", "back")
                assert p.diphthong == bool(p.offglide)
                assert not p.place
            elif p.kind == "consonant":
                assert p.place and p.manner and not p.height
    assert ARPABET["AW"].diphthong and ARPABET["UW"].rounded and ARPABET["P"].place == "bilabial"
    assert MOCHA["@"].backness == "central" and SAMPA_DE["y:"].rounded and SAMPA_DE["y:"].backness == "front"


def test_known_examples():
    words = "sp DH AH0 B ER1 CH K AH0 N UW1 F IY1 L W".split()
    assert to_units(words, "2vis") == ["closed", "open", "open", "closed"] + ["open"] * 10
    assert to_units(words, "pbVis") == ["rest", "etc", "AI", "MBP", "E", "etc", "etc", "AI", "etc", "U", "FV", "E", "L", "WQ"]
    assert to_units(["IY", "AA", "UW", "M", "V", "S"], "sVis") == ["V_front", "V_open", "V_back", "C_bilabial",
                                                                   "C_labiodental", "C_other"]
    assert to_units(["AY", "AW", "EY", "OY", "OW", "SH", "W", "L", "R", "TH"], "eVis") == [
        "D_aI", "D_aU", "D_eI", "D_OI", "D_oU", "C_postalveolar", "C_labialvelar", "C_lateral", "C_rhotic", "C_dental"]
    assert to_units(["ai", "au", "ei", "oi", "ou", "i@", "u@"], "eVis", "mocha") == [
        "D_aI", "D_aU", "D_eI", "D_OI", "D_oU", "D_eI", "D_oU"]
    assert to_units(["aI", "aU", "OY", "y:", "pf", "C", "R"], "eVis", "sampa-de") == [
        "D_aI", "D_aU", "D_OI", "V_round", "C_labiodental", "C_dorsal", "C_rhotic"]
    assert to_units(["AH1", "ah"], "phone") == ["AH", "AH"]
    assert unit_indices(["sil", "aa"], "2vis", "mocha").tolist() == [0, 1]


def test_unknown_phones_raise_instead_of_becoming_silence():
    with pytest.raises(UnknownPhoneError, match="'QQ' is not a phone of arpabet"):
        to_units(["AA", "QQ"], "2vis")
    with pytest.raises(UnknownPhoneError):
        SAMPA_DE.lookup("th")
    assert "a:" in SAMPA_DE and "breath" in MOCHA and "sp" in ARPABET


@pytest.mark.parametrize("ps", [ARPABET, MOCHA, SAMPA_DE], ids=lambda p: p.name)
def test_rhubarb_and_ovr_maps_cover_the_sets(ps):
    names = ps.names()
    rh = to_rhubarb(names, ps)
    ov = to_ovr(names, ps)
    assert set(rh) <= set(RHUBARB_SHAPES) and set(ov) <= set(OVR_VISEMES)
    if ps is not SAMPA_DE:
        assert set(rh) == set(RHUBARB_SHAPES) and set(ov) == set(OVR_VISEMES)


def test_rhubarb_and_ovr_examples():
    ph = ["sil", "M", "F", "L", "AA", "UW", "AO", "EH", "IY", "S", "W", "TH", "K", "R", "CH", "N", "D"]
    assert to_rhubarb(ph) == ["X", "A", "G", "H", "D", "F", "E", "C", "B", "B", "F", "B", "B", "B", "B", "B", "B"]
    assert to_ovr(ph) == ["sil", "PP", "FF", "nn", "aa", "ou", "oh", "E", "ih", "SS", "ou", "TH", "kk", "RR", "CH", "nn", "DD"]


def test_triphones_htk_notation():
    assert triphones(["sil", "a", "b"]) == ["sil+a", "sil-a+b", "a-b"]
    assert triphones(["x"]) == ["x"]
    assert triphones(["a", "sp", "b"], skip=["sp"]) == ["a+sp", "sp", "sp-b"]
    assert triphones(["a", "sp", "b"], skip=["sp"], transparent=True) == ["a+b", "sp", "a-b"]
    assert triphones(to_units(["P", "AA", "M"], "sVis")) == ["C_bilabial+V_open", "C_bilabial-V_open+C_bilabial",
                                                             "V_open-C_bilabial"]
    assert parse_triphone("a-b+c") == ("a", "b", "c") and parse_triphone("b+c") == (None, "b", "c")
    assert parse_triphone("a-b") == ("a", "b", None)
    with pytest.raises(ValueError, match="reserves"):
        triphones(["a-b"])
