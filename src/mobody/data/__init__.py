"""Offline datasets: the `Dataset` container, HDF5 and Minari import, validation, summaries.

Importing this package needs only NumPy and h5py; MuJoCo is loaded only when a task is named.
"""

from mobody.data.dataset import Dataset
from mobody.data.hdf5 import load_hdf5, save_hdf5
from mobody.data.minari import episodes_to_dataset, load_minari
from mobody.data.summary import summarize
from mobody.data.validate import DatasetError, validate

__all__ = [
    "Dataset",
    "DatasetError",
    "episodes_to_dataset",
    "load_hdf5",
    "load_minari",
    "save_hdf5",
    "summarize",
    "validate",
]
