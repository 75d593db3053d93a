"""The segmenter for structures the view shows as one class: every pixel gets that class.

An eggshell or a promontory patch has no anatomical regions to tell apart at the scale of the
view; the reconstructor has already cropped the cloud to the structure, so the mask only has
to carry the class. ``label`` names it; "" takes the scheme's first foreground class (the
priors list the structure that fills the view first: the egg's shell, the cochlea's
promontory).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from biomill_core.component import ComponentSpec
from biomill_core.errors import InputError
from biomill_core.hookspecs import hookimpl
from biomill_core.interfaces import Segmenter
from biomill_core.values import Image, LabelMask, LabelScheme


@dataclass(frozen=True)
class SingleClassConfig:
    label: str = ""  # "" = the scheme's first foreground class


class SingleClass(Segmenter):
    """Labels the whole image with one foreground class of the scheme."""

    def __init__(self, config: SingleClassConfig) -> None:
        self.config = config

    def segment(self, image: Image, scheme: LabelScheme) -> LabelMask:
        names = scheme.names
        if len(names) < 2:
            raise InputError(f"single_class needs a foreground class; the scheme is {names}")
        label = self.config.label or names[1]
        if label not in names[1:]:
            raise InputError(
                f"single_class: label {label!r} is not a foreground class; valid: "
                f"{', '.join(names[1:])}"
            )
        w, h = image.size
        return LabelMask(np.full((h, w), names.index(label), dtype=np.int64), scheme)


@hookimpl
def biomill_components() -> list[ComponentSpec[Any, Any]]:
    return [
        ComponentSpec(
            Segmenter,
            "single_class",
            SingleClass,
            SingleClassConfig,
            "Featureless structures (egg, promontory): every pixel is one foreground class.",
        )
    ]
