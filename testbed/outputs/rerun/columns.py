"""Component columns for ``rr.send_columns`` built straight from NumPy arrays (the recorder's fast path).

Sending a chunk of n rows per entity costs a few Arrow array constructions, independent of n, instead of Rerun's
per-archetype conversion of every row.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pyarrow as pa
import rerun as rr

from testbed.outputs.rerun.rrd_files import TIMELINE


def time_column(t: np.ndarray) -> list[rr.TimeColumn]:
    """The ``sim_time`` column of times ``t``, s, shape ``(n,)`` (durations in ns)."""
    nanos = np.rint(np.asarray(t, dtype=float) * 1e9).astype(np.int64).astype("timedelta64[ns]")
    return [rr.TimeColumn(TIMELINE, duration=nanos)]


@dataclasses.dataclass(frozen=True)
class ComponentColumns:
    """Builds component columns straight from NumPy arrays, without Rerun's per-archetype conversion.

    The descriptors and Arrow types are read once from Rerun's own archetypes and component batches,
    so they follow the installed Rerun version.
    """

    scalar: rr.ComponentDescriptor
    translation: rr.ComponentDescriptor
    quaternion: rr.ComponentDescriptor
    strip: rr.ComponentDescriptor
    position: rr.ComponentDescriptor
    vec3_type: pa.DataType
    vec4_type: pa.DataType
    strip_type: pa.DataType
    position_type: pa.DataType

    @classmethod
    def create(cls) -> ComponentColumns:
        (scalar,) = rr.Scalars.columns(scalars=[0.0])
        translation, quaternion = rr.Transform3D.columns(translation=[[0.0] * 3], quaternion=[[0.0, 0.0, 0.0, 1.0]])
        (strip,) = rr.LineStrips2D.columns(strips=[[[0.0, 0.0], [1.0, 0.0]]])
        (position,) = rr.Points2D.columns(positions=[[0.0, 0.0]])
        components = rr.components
        return cls(
            *(column.component_descriptor() for column in (scalar, translation, quaternion, strip, position)),
            vec3_type=components.Translation3DBatch([[0.0] * 3]).as_arrow_array().type,
            vec4_type=components.RotationQuatBatch([[0.0, 0.0, 0.0, 1.0]]).as_arrow_array().type,
            strip_type=components.LineStrip2DBatch([[[0.0, 0.0], [1.0, 0.0]]]).as_arrow_array().type,
            position_type=components.Position2DBatch([[0.0, 0.0]]).as_arrow_array().type,
        )

    def pose(self, pose: np.ndarray, offsets: np.ndarray) -> list[rr.ComponentColumn]:
        """``Transform3D`` translation and quaternion (x, y, z, w) from float32 ``(n, 7)``."""
        translation = pa.FixedSizeListArray.from_arrays(pa.array(pose[:, :3].ravel()), type=self.vec3_type)
        quaternion = pa.FixedSizeListArray.from_arrays(pa.array(pose[:, 3:].ravel()), type=self.vec4_type)
        return [
            rr.ComponentColumn(self.translation, rr.components.Translation3DBatch(translation), offsets=offsets),
            rr.ComponentColumn(self.quaternion, rr.components.RotationQuatBatch(quaternion), offsets=offsets),
        ]

    def segments(self, segments: np.ndarray, offsets: np.ndarray) -> list[rr.ComponentColumn]:
        """``LineStrips2D:strips``, one two-point strip per row, from float32 ``(n, 2, 2)``."""
        return self.strips(segments.reshape(-1, 2), 2 * offsets, offsets)

    def strips(self, points: np.ndarray, lengths: np.ndarray, offsets: np.ndarray) -> list[rr.ComponentColumn]:
        """``LineStrips2D:strips``, one strip per row: float32 points ``(m, 2)``, strip k spanning
        ``points[lengths[k]:lengths[k + 1]]``."""
        flat = pa.array(np.ascontiguousarray(points, dtype=np.float32).ravel())
        points = pa.FixedSizeListArray.from_arrays(flat, type=self.strip_type.value_type)
        strips = pa.ListArray.from_arrays(pa.array(lengths), points, type=self.strip_type)
        return [rr.ComponentColumn(self.strip, rr.components.LineStrip2DBatch(strips), offsets=offsets)]

    def points(self, points: np.ndarray, offsets: np.ndarray) -> list[rr.ComponentColumn]:
        """``Points2D:positions`` from float32 ``(m, 2)``: row k holds ``points[offsets[k]:offsets[k + 1]]``."""
        flat = pa.array(np.ascontiguousarray(points, dtype=np.float32).ravel())
        positions = pa.FixedSizeListArray.from_arrays(flat, type=self.position_type)
        return [rr.ComponentColumn(self.position, rr.components.Position2DBatch(positions), offsets=offsets)]

    def scalars(self, values: np.ndarray, offsets: np.ndarray) -> list[rr.ComponentColumn]:
        """``Scalars:scalars`` from float64 ``(n,)``."""
        return [rr.ComponentColumn(self.scalar, rr.components.ScalarBatch(pa.array(values)), offsets=offsets)]
