"""Validation of the trackers on labelled volumes (``echoguide validate``).

:mod:`~echoguide.validation.labels` reads a folder of ``.nrrd`` / ``.seq.nrrd``
volumes with JSON ground truth, :mod:`~echoguide.validation.evaluate` runs the
trackers with default settings (and the RANSAC peer) and measures their
errors, :mod:`~echoguide.validation.report` writes the markdown table and PNG
montages.
"""

from echoguide.validation.evaluate import VolumeResult, evaluate, summarize, summarize_by_field_of_view
from echoguide.validation.labels import LabelError, LabelledVolume, load_labelled_folder, parse_labels

__all__ = ["LabelError", "LabelledVolume", "VolumeResult", "evaluate", "load_labelled_folder", "parse_labels",
           "summarize", "summarize_by_field_of_view"]
