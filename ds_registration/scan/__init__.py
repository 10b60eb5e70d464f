"""Scans: point cloud to mesh, rigid pre-alignment, the scan-to-template chain and its output folders.
Builds on :mod:`ds_registration.matching`."""

from ds_registration.scan.meshing import ScanError, ScanMesh, mesh_point_cloud
from ds_registration.scan.pipeline import ScanRegistrationResult, mesh_scan, register_scan_mesh, register_scan_to_template
from ds_registration.scan.prealign import rigid_prealign

__all__ = ["ScanError", "ScanMesh", "mesh_point_cloud", "ScanRegistrationResult", "mesh_scan", "register_scan_mesh", "register_scan_to_template", "rigid_prealign"]
