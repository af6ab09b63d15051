"""Sweep data sets (miniapp.datasets): regeneration."""

from __future__ import annotations

import pytest

from miniapp import datasets as D
from miniapp.volume import volume_info


def test_regenerating_with_fewer_blocks_removes_the_old_block_files(tmp_path):
    eight = D.DatasetSpec("perlin", "perlin", (8, 8, 8), blocks=(2, 2, 2))
    assert D.generate(tmp_path, eight)["written"] == 8
    other = tmp_path / "perlin" / "notes-b1.h5"           # not a block file of the set: kept
    other.write_text("x")
    two = D.DatasetSpec("perlin", "perlin", (8, 8, 8), blocks=(1, 1, 2))
    assert D.generate(tmp_path, two)["written"] == 2
    assert sorted(p.name for p in (tmp_path / "perlin").glob("perlin-b*.h5")) == [
        "perlin-b00000.h5", "perlin-b00001.h5"]
    assert other.exists() and D.is_complete(tmp_path, two)
    assert tuple(volume_info(D.pattern(tmp_path, two), "/data").dims) == (8, 8, 8)   # no overlap


def test_a_typo_in_a_data_set_field_is_refused_with_the_known_ones():
    with pytest.raises(D.DatasetError, match=r"unknown field\(s\) block, octave \(known for "
                                             r"perlin: kind, dims, blocks, seed, octaves, frequency\)"):
        D.DatasetSpec.from_table("perlin", {"kind": "perlin", "dims": [8, 8, 8], "block": [1, 1, 1],
                                            "octave": 1})
    spec = D.DatasetSpec.from_table("rt", {"kind": "rayleigh-taylor", "dims": [8, 8, 8], "width": 0.1})
    assert spec.params == {"width": 0.1}
    with pytest.raises(D.DatasetError, match="thickness"):          # another kind's knob
        D.DatasetSpec.from_table("p", {"kind": "perlin", "dims": [8, 8, 8], "thickness": 0.1})
