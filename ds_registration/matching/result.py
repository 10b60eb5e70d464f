"""The result of a Deep Shells registration, and its assembly in the caller's vertices and units."""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.spatial

from ds_registration.geometry.preprocess import PreparedShape
from ds_registration.matching.quality import RegistrationQuality


__all__ = ['DeepShellsResult', 'follow_nearest_kept', 'assemble_result']


@dataclasses.dataclass
class DeepShellsResult:
    """The outcome of :func:`registration_deep_shells`. Indices refer to the caller's input vertices.

    Attributes
    ----------
    correspondence_set : (n_source, 2) int64
        ``[source_vertex, target_vertex]`` for every source vertex (as Open3D's ``correspondence_set``).
    inverse_correspondence_set : (n_target, 2) int64
        ``[target_vertex, source_vertex]`` for every target vertex.
    deformed_source_vertices : (n_source, 3) float64
        The source deformed onto the target, in the target's input units.
    source_faces : (m, 3) int64
        Faces of the source (for :meth:`deformed_source_mesh`).
    fitness : float
        Fraction of source vertices whose deformed position lies within ``max_correspondence_distance``
        of their corresponding target vertex.
    inlier_rmse : float
        RMS of those distances over the inliers (target units).
    residuals : (n_source,) float64
        Distance from each deformed source vertex to its corresponding target vertex (target units).
    confidence : (n_source,) float64 in [0, 1]
        How distinct each match is among its target neighbourhood in the final product embedding
        (a soft assignment); 0 for vertices dropped by cleaning (matched through a kept neighbour).
    timings : dict
        Seconds per stage.
    max_correspondence_distance : float
        The inlier threshold of ``fitness`` (target units).
    quality : RegistrationQuality
        The verdict (:mod:`ds_registration.matching.quality`): ``quality.ok``, ``quality.reasons`` (why not, in
        words: a mirrored match, a torn deformation, inconsistent directions, an ambiguous pose) and
        ``quality.figures``. Check it before trusting the maps: a wrong match can still fit closely.
    """

    correspondence_set: np.ndarray
    inverse_correspondence_set: np.ndarray
    deformed_source_vertices: np.ndarray
    source_faces: np.ndarray
    fitness: float
    inlier_rmse: float
    residuals: np.ndarray
    confidence: np.ndarray
    timings: dict
    max_correspondence_distance: float
    quality: RegistrationQuality | None = None

    @property
    def source_to_target(self) -> np.ndarray:
        """(n_source,) target vertex of each source vertex."""
        return self.correspondence_set[:, 1]

    @property
    def target_to_source(self) -> np.ndarray:
        """(n_target,) source vertex of each target vertex."""
        return self.inverse_correspondence_set[:, 1]

    def transfer_to_target(self, values: np.ndarray) -> np.ndarray:
        """Carry per-source-vertex data (labels, colours, ...) to every target vertex along the map."""
        values = np.asarray(values)
        if values.shape[0] != self.correspondence_set.shape[0]:
            raise ValueError(f"expected one value per source vertex ({self.correspondence_set.shape[0]}), got {values.shape[0]}")
        return values[self.target_to_source]

    def transfer_to_source(self, values: np.ndarray) -> np.ndarray:
        """Carry per-target-vertex data to every source vertex along the map."""
        values = np.asarray(values)
        if values.shape[0] != self.inverse_correspondence_set.shape[0]:
            raise ValueError(f"expected one value per target vertex ({self.inverse_correspondence_set.shape[0]}), got {values.shape[0]}")
        return values[self.source_to_target]

    def transfer_landmarks_to_target(self, source_indices) -> np.ndarray:
        """Target vertex indices of the given source landmark vertices."""
        return self.source_to_target[np.asarray(source_indices, dtype=np.int64)]

    def deformed_source_mesh(self):
        """The deformed source as an ``open3d.geometry.TriangleMesh`` (target units)."""
        from ds_registration.geometry.shape import Shape

        return Shape(self.deformed_source_vertices, self.source_faces).to_open3d()

    def __repr__(self) -> str:
        return (
            f"DeepShellsResult(source vertices={len(self.correspondence_set)}, target vertices="
            f"{len(self.inverse_correspondence_set)}, fitness={self.fitness:.4f}, inlier_rmse={self.inlier_rmse:.4g}, "
            f"seconds={sum(self.timings.values()):.2f}, {'ok' if self.quality is None or self.quality.ok else 'NOT ok: ' + '; '.join(self.quality.reasons)})"
        )


def follow_nearest_kept(input_vertices: np.ndarray, vertex_map: np.ndarray) -> np.ndarray:
    """For every input vertex, the cleaned vertex standing in for it (itself if kept, else the nearest)."""
    stand_in = np.full(input_vertices.shape[0], -1, dtype=np.int64)
    stand_in[vertex_map] = np.arange(vertex_map.size)
    dropped = np.flatnonzero(stand_in < 0)
    if dropped.size:
        _, nearest = scipy.spatial.cKDTree(input_vertices[vertex_map]).query(input_vertices[dropped])
        stand_in[dropped] = nearest
    return stand_in


def assemble_result(px: PreparedShape, py: PreparedShape, refined, max_distance, timings, rotation, translation) -> DeepShellsResult:
    # Cleaning may have dropped vertices (small components, unreferenced points): they follow the
    # nearest kept vertex, with confidence 0, so every input vertex gets an answer.
    src_stand_in = follow_nearest_kept(px.input_vertices, px.report.vertex_map)
    tgt_stand_in = follow_nearest_kept(py.input_vertices, py.report.vertex_map)
    kept_x = np.zeros(src_stand_in.size, dtype=bool)
    kept_x[px.report.vertex_map] = True

    k = refined.tau.shape[0]
    displacement = px.evecs[:, :k] @ refined.tau  # on the full-detail source, not the smoothed one
    # Source input vertex -> target input vertex: through the stand-ins and the cleaned map.
    map_src = py.report.vertex_map[refined.map_xy[src_stand_in]]
    map_tgt = px.report.vertex_map[refined.map_yx[tgt_stand_in]]
    source_norm = px.transform.apply(px.input_vertices) @ rotation.T + translation
    deformed = py.transform.inverse(source_norm + displacement[src_stand_in])
    confidence = np.where(kept_x, refined.confidence[src_stand_in], 0.0)

    residuals = np.linalg.norm(deformed - py.input_vertices[map_src], axis=1)
    if max_distance is None:
        max_distance = 0.02 * np.sqrt(py.shape.area) / py.transform.scale
    inliers = residuals <= max_distance
    fitness = float(inliers.mean())
    rmse = float(np.sqrt(np.mean(residuals[inliers] ** 2))) if inliers.any() else 0.0
    return DeepShellsResult(
        correspondence_set=np.stack([np.arange(src_stand_in.size), map_src], axis=1),
        inverse_correspondence_set=np.stack([np.arange(tgt_stand_in.size), map_tgt], axis=1),
        deformed_source_vertices=deformed,
        source_faces=px.input_faces,
        fitness=fitness,
        inlier_rmse=rmse,
        residuals=residuals,
        confidence=confidence,
        timings=timings,
        max_correspondence_distance=float(max_distance),
    )
