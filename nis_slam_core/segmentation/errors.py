"""Exceptions raised by segmentation inference; each message names the file or the shape."""


class SegmentationError(Exception):
    """Base class of every error the segmentation package raises on bad input."""


class ModelLoadError(SegmentationError):
    """A model file is missing, corrupt, or has inputs/outputs this package cannot run."""


class InputLayoutError(SegmentationError):
    """An image does not have the expected HxWx3 uint8 RGB layout."""


class LabelMapError(SegmentationError):
    """A label map file is missing, not valid YAML, or does not match the schema."""


class ClassCountError(SegmentationError):
    """The model's number of classes does not match the label map."""


class ModelOutputError(SegmentationError):
    """A model produced outputs of an unexpected shape or non-finite values."""
