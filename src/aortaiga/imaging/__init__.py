"""Imaging front end: volumes in LPS mm, enhancement, segmentation, tracking, surfaces.

Stands alone: imports nothing of aortaiga's but the leaf modules ``errors``, ``_atomic``,
``_plane_sampling``, ``_levels`` and ``_config`` (float64 JAX for ``image_field``).

Every public name is imported from its module on first access (PEP 562): reading a DICOM
header imports neither JAX (:mod:`~aortaiga.imaging.image_field` is the one module here built
on it) nor the segmentation, tracking and phantom modules."""

from __future__ import annotations

import lazy_loader as _lazy

#: module -> the public names it gives this package (each imported on first access)
_MODULE_NAMES = {
    "volume": ("Volume",),
    "dicom": (
        "SeriesInfo", "describe_series", "list_series", "load_series", "orientation_label",
        "rgb_to_gray"
    ),
    "formats": ("load_volume", "read_metaimage", "read_nifti", "read_nrrd", "write_nifti"),
    "reformat": (
        "lps_permutation", "minmax_to_uint8", "permute_axes", "resample_to_grid", "to_axial",
        "uint8_to_intensity"
    ),
    "dicom_write": ("DicomWriteOptions", "write_dicom_series"),
    "phantom": ("PhantomAnatomy", "PhantomTruth", "TubeTruth", "make_phantom", "write_phantom_series"),
    "enhance": (
        "enhancement_figure", "equalize_adaptive", "equalize_histogram", "gamma_correction",
        "minmax_scale"
    ),
    "segment": (
        "SectionProperties", "bridge_gaps", "canny_edges", "fill_from_seed", "link_edges",
        "region_grow", "section_properties", "segment_cross_section"
    ),
    "track": (
        "SectionRecord", "TrackingResult", "TrackOptions", "TrackStop", "track_aorta",
        "track_aorta_reference"
    ),
    "branches": ("SUPRA_AORTIC_NAMES", "BranchOptions", "BranchOstium", "find_branch_ostia"),
    "surface": ("estimate_lumen_level", "lumen_surface", "mesh_signed_volume", "write_mesh"),
    "image_field": ("BoundaryEstimate", "ImageField", "LumenImage", "lumen_image", "noise_sigma"),
}


__all__ = [
    # volumes and readers
    "Volume",
    "SeriesInfo",
    "describe_series",
    "list_series",
    "load_series",
    "orientation_label",
    "rgb_to_gray",
    "load_volume",
    "read_metaimage",
    "read_nifti",
    "read_nrrd",
    # reformatting
    "lps_permutation",
    "minmax_to_uint8",
    "permute_axes",
    "resample_to_grid",
    "to_axial",
    "uint8_to_intensity",
    # writers
    "DicomWriteOptions",
    "write_dicom_series",
    "write_nifti",
    # phantoms
    "PhantomAnatomy",
    "PhantomTruth",
    "TubeTruth",
    "make_phantom",
    "write_phantom_series",
    # enhancement
    "enhancement_figure",
    "equalize_adaptive",
    "equalize_histogram",
    "gamma_correction",
    "minmax_scale",
    # segmentation
    "SectionProperties",
    "bridge_gaps",
    "canny_edges",
    "fill_from_seed",
    "link_edges",
    "region_grow",
    "section_properties",
    "segment_cross_section",
    # tracking and branches
    "SectionRecord",
    "TrackingResult",
    "TrackOptions",
    "TrackStop",
    "track_aorta",
    "track_aorta_reference",
    "SUPRA_AORTIC_NAMES",
    "BranchOptions",
    "BranchOstium",
    "find_branch_ostia",
    # surfaces and image fields
    "estimate_lumen_level",
    "lumen_surface",
    "mesh_signed_volume",
    "write_mesh",
    "BoundaryEstimate",
    "ImageField",
    "LumenImage",
    "lumen_image",
    "noise_sigma",
]

__getattr__, _, _ = _lazy.attach(__name__, submod_attrs=_MODULE_NAMES)


def __dir__() -> list[str]:
    return list(__all__)
