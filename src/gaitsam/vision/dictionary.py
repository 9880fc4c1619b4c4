"""ArUco dictionaries by name or from an OpenCV YAML file, and the vision error type."""

from __future__ import annotations

from pathlib import Path

import cv2


class VisionError(ValueError):
    """Bad vision input (video, calibration, dictionary, board); the message says what to fix."""


PREDEFINED_DICTIONARIES: tuple[str, ...] = tuple(
    sorted(name for name in dir(cv2.aruco) if name.startswith("DICT_") and name.upper() == name)
)
"""Names OpenCV knows, e.g. ``DICT_4X4_50``, ``DICT_6X6_250``, ``DICT_APRILTAG_36H11``."""


def get_dictionary(spec: str | Path) -> cv2.aruco.Dictionary:
    """An ArUco dictionary from a predefined name (``"DICT_6X6_250"``) or a YAML file.

    A YAML file is OpenCV's custom-dictionary format (``nmarkers``, ``markersize``,
    ``marker_<i>`` bit strings), as written by ``Dictionary.writeDictionary``.

    Raises
    ------
    VisionError
        When the name is unknown and no such file exists, or the file is not a dictionary.
    """
    text = str(spec)
    name = text.upper()
    if not name.startswith("DICT_"):
        name = "DICT_" + name
    if name in PREDEFINED_DICTIONARIES:
        return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))
    path = Path(text)
    if path.suffix.lower() in (".yml", ".yaml", ".json") or path.exists():
        if not path.is_file():
            raise VisionError(f"dictionary file {path} not found; give an existing YAML file or a predefined name")
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
        try:
            dictionary = cv2.aruco.Dictionary()
            ok = fs.isOpened() and dictionary.readDictionary(fs.root())
        except cv2.error:
            ok = False
        finally:
            fs.release()
        if not ok or dictionary.bytesList is None or len(dictionary.bytesList) == 0:
            raise VisionError(
                f"{path}: not an ArUco dictionary (expected fields nmarkers, markersize, marker_0, ... "
                "as written by cv2.aruco.Dictionary.writeDictionary)"
            )
        return dictionary
    raise VisionError(
        f"unknown ArUco dictionary {text!r}; use one of {', '.join(PREDEFINED_DICTIONARIES)} "
        "or the path of a custom dictionary YAML file"
    )


def dictionary_size(dictionary: cv2.aruco.Dictionary) -> int:
    """Number of markers in ``dictionary``."""
    return int(dictionary.bytesList.shape[0])
