import numpy as np
import pytest

from aortaiga.errors import SeedError
from aortaiga.imaging import Volume
from aortaiga.imaging.phantom import make_phantom
from aortaiga.imaging.reformat import to_axial
from aortaiga.imaging.seed import find_descending_aorta_seed


@pytest.mark.parametrize(
    "modality, orientation, spacing",
    [("MR", "axial", (2.0, 1.6, 1.6)), ("CT", "coronal", (1.8, 1.4, 2.2)),
     ("MR", "coronal", (2.5, 1.2, 1.0))],  # thick coronal slices: 2.5 x 1.0 mm axial pixels
)
def test_automatic_seed_lies_in_the_descending_aorta(modality, orientation, spacing):
    fov = (240.0, 256.0, 256.0) if orientation == "axial" else (240.0, 250.0, 256.0)
    shape = tuple(int(f / s) for f, s in zip(fov, spacing))
    vol, truth = make_phantom(shape=shape, spacing=spacing, modality=modality, orientation=orientation, seed=3)
    seed = find_descending_aorta_seed(to_axial(vol))
    d, s, seg = truth.closest(seed[None])
    # Well inside the lumen (radius ~10-12 mm there), on the descending segment, on the path.
    assert d[0] < -5.0
    assert truth.aorta.segment_at(s)[0] == truth.aorta.segment_at(
        np.array([truth.path_range[1] - 20.0])
    )[0]
    # Below the arch (the tracker moves upwards from the seed).
    assert s[0] > truth.segment_ranges["descending"][0]


def test_no_vessel_gives_seed_error():
    rng = np.random.default_rng(0)
    vol = Volume(rng.normal(100, 5, size=(20, 64, 64)).astype(np.float32), np.diag([2.0, 1.0, 1.0, 1.0]))
    with pytest.raises(SeedError, match="--seed"):
        find_descending_aorta_seed(vol)


def test_automatic_seed_keeps_a_diameter_from_the_field_edge():
    """A descending aorta that reaches the stack's lowest slices: the seed is not put on them
    (from one slice above the edge both tracking passes ended at the field's edge at once, and
    the MR phantom of seed 4 gave no reconstruction at all)."""
    from aortaiga.imaging.track import track_aorta

    vol, truth = make_phantom(modality="MR", orientation="axial", seed=4)
    axial = to_axial(vol)
    seed = find_descending_aorta_seed(axial)
    assert truth.signed_distance(seed[None])[0] < -5.0  # well inside the aorta
    height = seed[2] - axial.index_to_lps(np.zeros(3))[2]
    assert height >= 15.0  # one diameter of the phantom's descending aorta (~20 mm), give or take a probe slice
    track = track_aorta(axial, seed)
    assert {st.end: st.natural for st in track.stops} == {"proximal": True, "distal": True}
