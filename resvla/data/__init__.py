"""Datasets: the LeRobotDataset v3.0 format (writer, reader), normalization stats, training chunks."""

from resvla.data.format import DatasetWriter, StoredDataset, read_dataset

__all__ = ["DatasetWriter", "StoredDataset", "read_dataset"]
