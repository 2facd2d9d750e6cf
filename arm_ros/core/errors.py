"""User-facing errors: each says which file, topic or field is wrong, so the CLI prints it as one line."""


class ArmError(Exception):
    """Base class of the errors the CLI and nodes report as a message instead of a traceback."""


class PresetError(ArmError):
    """A topic preset cannot be found or is malformed."""


class BagError(ArmError):
    """A bag cannot be opened or lacks what the preset asks for."""


class ImageError(ArmError):
    """An image message cannot be decoded (unknown encoding, wrong size, corrupt data)."""


class StateError(ArmError):
    """Joint-state messages do not give a finite 14-D state (missing joints, wrong count, NaN)."""

    def __init__(self, topic: str, what: str) -> None:
        super().__init__(f"{topic}: {what}")
        self.topic = topic
        self.what = what
