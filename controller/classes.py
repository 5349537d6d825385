"""The pixel classes of every mask in the project: segmenter output, rendered ground truth, files.

A class id is the index of its name in `CLASSES`; mask files store the id per pixel.
"""

from __future__ import annotations

CLASSES = ("background", "tomato", "branch")
CLASS_BACKGROUND, CLASS_TOMATO, CLASS_BRANCH = (CLASSES.index(c) for c in CLASSES)

RIPENESS = ("green", "turning", "ripe")  # a fruit's ripeness stage, the index is its id
RIPENESS_OF = {"green": "green", "unripe": "green", "turning": "turning", "half_ripened": "turning",
               "red": "ripe", "ripe": "ripe", "fully_ripened": "ripe"}  # names used by scenes and label sets
