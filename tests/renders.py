"""One render of each synthetic sequence per test process.

Test files that need every frame of a ``monoslam synth`` sequence in memory ask
:func:`rendered` instead of rendering in a module fixture of their own: a sequence asked
for by several tests or files is generated and rendered once per pytest process (once per
xdist worker). The images are read-only, so a test that draws into one fails instead of
changing the input of the tests after it.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
from monoslam.filters.camera import CameraModel
from monoslam.tools.io.dataset_base import InMemorySequence
from monoslam.tools.io.synth import SyntheticSequence, SynthOptions, generate


@dataclass(frozen=True)
class Rendered:
    """A generated sequence (scene, poses, target) and all its frames rendered."""

    sequence: SyntheticSequence
    data: InMemorySequence

    @property
    def camera(self) -> CameraModel:
        """The sequence's camera (``SyntheticSequence.camera``)."""
        return self.sequence.camera

    def frames(self) -> list[tuple[float, np.ndarray]]:
        """(timestamp_s, (H, W) uint8 read-only) of every frame, as
        ``SyntheticSequence.frames`` yields them, without rendering them again."""
        return [(frame.timestamp_s, frame.gray) for frame in self.data.frames]


@functools.cache
def rendered(options: SynthOptions) -> Rendered:
    """The sequence of ``options`` with every frame rendered (cached per process)."""
    sequence = generate(options)
    data = InMemorySequence.from_rendered(sequence)
    for frame in data.frames:
        frame.gray.setflags(write=False)
    return Rendered(sequence, data)
