"""Cohorts: reconstruct every study of a folder tree or manifest on Dask distributed.

:func:`run_cohort` finds the studies (:func:`discover_studies`: each DICOM series once, by its
SeriesInstanceUID, and each NIfTI/MetaImage/NRRD file), runs :func:`aortaiga.pipeline.reconstruct`
for each on a Dask worker into ``OUT/<study-id>/`` (the single-run contract: atomic, nothing
partial), and keeps ``OUT/cohort.csv`` (appended as studies finish), ``cohort.json`` and
``cohort.html``. Study ids carry no patient identifier (hashes of the UIDs or of a file's bytes,
or ids a manifest gives), and neither do the records, logs or task keys. The command line is
``aortaiga batch``.

All geometry in the records is in millimetres (diameters, lengths), as in the studies' files.
"""

from ._cohort import CohortOptions, CohortProgress, CohortResult, cohort_salt, dashboard_link, run_cohort
from ._discover import Study, discover_studies, file_study_id, series_study_id
from ._table import COLUMNS

__all__ = ["run_cohort", "CohortOptions", "CohortProgress", "CohortResult", "Study", "discover_studies",
           "series_study_id", "file_study_id", "COLUMNS", "dashboard_link", "cohort_salt"]
