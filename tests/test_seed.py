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


def test_an_automatic_seed_on_the_field_edge_is_moved_up_when_it_gives_no_path(tmp_path):
    """The MR phantom of seed 4: the tube's lowest point lies on the stack's second slice, where
    both tracking passes end at the field's edge at once; the pipeline then seeds one diameter
    higher (and where the lowest point works, nothing changes)."""
    from aortaiga.pipeline import reconstruct

    vol, truth = make_phantom(modality="MR", orientation="axial", seed=4)
    axial = to_axial(vol)
    low, high = find_descending_aorta_seed(axial), find_descending_aorta_seed(axial, above_edge=True)
    edge = axial.index_to_lps(np.zeros(3))[2]
    assert low[2] - edge < 5.0 and high[2] - edge >= 15.0  # one diameter (~20 mm), give or take a probe step
    for point in (low, high):
        assert truth.signed_distance(point[None])[0] < -5.0  # both well inside the aorta
    from aortaiga.imaging.dicom_write import DicomWriteOptions, write_dicom_series

    write_dicom_series(vol, tmp_path / "dicom", modality="MR", options=DicomWriteOptions(seed=4))
    res = reconstruct(tmp_path / "dicom", tmp_path / "out", figures=False)
    assert res.report["parameters"]["seed_source"].startswith("automatic (one diameter above")
    assert np.allclose(res.report["parameters"]["seed_lps"], high)
    assert res.report["sizes"]["centerline_length_mm"] > 200
