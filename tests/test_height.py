import math

import pytest

from companion.core.height import HeightConfig, height_above_deck

FUSED, RAW = HeightConfig(), HeightConfig(source="rangefinder")


def test_beam_on_the_deck_reads_the_height_above_the_deck():
    h = height_above_deck(FUSED, 4.0, 0.05, 0.0, 0.0, alt_above_home_m=4.03)
    assert h.height_m == pytest.approx(4.0) and h.source == "deck" and h.by_altitude


def test_beam_beside_the_deck_reads_the_ground_and_is_corrected():
    h = height_above_deck(FUSED, 4.5, 0.05, 0.0, 0.0, alt_above_home_m=3.98)
    assert h.height_m == pytest.approx(4.0) and h.source == "ground" and h.by_altitude


def test_only_the_fused_height_tells_deck_from_ground_by_the_altitude():
    assert not height_above_deck(RAW, 4.0, 0.05, 0.0, 0.0, 4.0).by_altitude                 # assumed the deck
    assert not height_above_deck(FUSED, 4.0, 0.05, 0.0, 0.0, alt_above_home_m=None).by_altitude


def test_the_paper_takes_the_raw_reading_and_jumps_at_the_edge():
    assert height_above_deck(RAW, 4.5, 0.05, 0.0, 0.0, 3.98).height_m == 4.5


def test_tilt_is_corrected():
    h = height_above_deck(FUSED, 4.0 / math.cos(0.2), 0.05, 0.2, 0.0, alt_above_home_m=4.0)
    assert h.height_m == pytest.approx(4.0)


def test_stale_rangefinder_falls_back_to_altitude_above_home():
    h = height_above_deck(FUSED, 4.0, 1.0, 0.0, 0.0, alt_above_home_m=3.7)
    assert h.height_m == 3.7 and h.source == "altitude"
    assert height_above_deck(RAW, 4.0, 1.0, 0.0, 0.0, 3.7) is None


def test_unknown_source_is_refused():
    with pytest.raises(ValueError, match="source"):
        HeightConfig(source="baro")


def test_a_reading_at_the_sensors_minimum_is_the_deck_while_the_altitude_allows_it():
    # 0.2 m minimum: on the deck, or 5 cm above it, it reads 0.2; the EKF's altitude may be a few cm below home.
    for alt in (-0.12, -0.05, 0.0, 0.05, 0.15):
        h = height_above_deck(FUSED, 0.2, 0.05, 0.0, 0.0, alt_above_home_m=alt, range_min_m=0.2)
        assert h.source == "deck" and 0.0 <= h.height_m <= 0.2
    # Without the minimum's meaning, a reading of 0.2 with the altitude 0.12 m below home looked like the ground.
    assert height_above_deck(FUSED, 0.2, 0.05, 0.0, 0.0, alt_above_home_m=-0.12).source == "ground"
    # Above the ground beside the deck (0.5 m below its top) a reading at the minimum is the ground.
    assert height_above_deck(FUSED, 0.2, 0.05, 0.0, 0.0, alt_above_home_m=-0.35, range_min_m=0.2).source == "ground"
