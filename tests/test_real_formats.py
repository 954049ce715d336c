"""Every export format of the same real airway (the LIDC tree, decimated to 20k faces, in LPS as
3D Slicer writes it) loads to the same surface, and a Slicer-style .vtk and .vtp give the same
tree as the STL; label maps (NIfTI, NRRD) are meshed in their physical frame; a damaged file of
any format is a one-line MeshError."""

from __future__ import annotations

import meshio
import nibabel
import nrrd
import numpy as np
import pytest
import trimesh
from realdata import LIDC_LABEL, RAS2LPS, decimate, lidc_mesh, polydata, real_file
from vtkmodules.vtkIOLegacy import vtkPolyDataWriter
from vtkmodules.vtkIOXML import vtkXMLPolyDataWriter

from planner.core.cache import using_cache_dir
from planner.core.errors import MeshError
from planner.world.mesh.readers import is_mesh_file, mesh_format, read_mesh
from planner.world.phantom import load_phantom


@pytest.fixture(scope="module")
def exports(tmp_path_factory):
    """{format name: path} of one airway written in every format, and the STL's Phantom."""
    folder = tmp_path_factory.mktemp("formats")
    with using_cache_dir(folder / "cache"):
        mesh = decimate(lidc_mesh(), 20_000)
        mesh.apply_transform(RAS2LPS)  # Slicer's export frame
        paths = {"stl": folder / "a.stl", "stl_ascii": folder / "a_ascii.stl", "obj": folder / "a.obj",
                 "ply": folder / "a.ply", "off": folder / "a.off", "glb_m": folder / "a.glb",
                 "vtu": folder / "a.vtu", "vtk_ascii_ugrid": folder / "a_ugrid.vtk"}
        mesh.export(paths["stl"])
        paths["stl_ascii"].write_text(trimesh.exchange.stl.export_stl_ascii(mesh))
        for k in ("obj", "ply", "off"):
            mesh.export(paths[k])
        mesh.copy().apply_scale(0.001).export(paths["glb_m"])  # glTF is in metres
        meshio.write(str(paths["vtu"]), meshio.Mesh(mesh.vertices, [("triangle", mesh.faces)]))
        meshio.write(str(paths["vtk_ascii_ugrid"]), meshio.Mesh(mesh.vertices, [("triangle", mesh.faces)]), binary=False)
        for name, binary in (("vtk_binary", True), ("vtk_ascii", False)):  # what Slicer's Save writes
            w = vtkPolyDataWriter()
            w.SetInputData(polydata(mesh))
            paths[name] = folder / f"{name}.vtk"
            w.SetFileName(str(paths[name]))
            w.SetFileTypeToBinary() if binary else w.SetFileTypeToASCII()
            w.Write()
        w = vtkXMLPolyDataWriter()
        w.SetInputData(polydata(mesh))
        paths["vtp"] = folder / "a.vtp"
        w.SetFileName(str(paths["vtp"]))
        w.Write()
        yield paths, load_phantom(paths["stl"])


@pytest.mark.parametrize("fmt", ["stl_ascii", "obj", "ply", "off", "glb_m", "vtu", "vtk_ascii_ugrid", "vtk_binary",
                                 "vtk_ascii", "vtp"])
def test_every_format_loads_the_same_surface(exports, fmt):
    paths, ref = exports
    ph = load_phantom(paths[fmt])
    assert len(ph.mesh.faces) == len(ref.mesh.faces)
    assert abs(ph.mesh.volume - ref.mesh.volume) < 1e-3 * ref.mesh.volume  # float32 STL/VTK vs float64
    np.testing.assert_allclose(ph.entry.origin_mm, ref.entry.origin_mm, atol=0.05)
    assert ph.units == ("m" if fmt == "glb_m" else "mm")


@pytest.mark.parametrize("fmt", ["vtk_binary", "vtp"])
def test_slicer_vtk_and_vtp_give_the_stl_tree(exports, fmt):
    paths, ref = exports
    a, b = ref.tree, load_phantom(paths[fmt]).tree
    assert a.names() == b.names()
    for x, y in zip(a.branches, b.branches):
        assert abs(x.length_mm - y.length_mm) < 1.0 and abs(x.mean_radius_mm - y.mean_radius_mm) < 0.1, x.name


def test_format_names():
    assert mesh_format("Segmentation.seg.nrrd") == ".seg.nrrd" and mesh_format("a.NII.GZ") == ".nii.gz"
    assert is_mesh_file("x.vtp") and is_mesh_file("x.glb") and not is_mesh_file("notes.txt")
    assert not is_mesh_file("archive.tar.gz")


def test_nrrd_label_map_is_meshed_in_its_lps_frame(tmp_path):
    # the same label as a Slicer .seg.nrrd (LPS space, a named segment among two labels): its
    # surface is the NIfTI's (RAS world) turned into LPS
    src = real_file(LIDC_LABEL)
    img = nibabel.load(str(src))
    data = np.asarray(img.dataobj).astype(np.uint8)
    crop = data[:, :, -30:]  # the top 90 mm: the trachea (keeps the test fast)
    aff = img.affine.copy()
    aff[:3, 3] = aff[:3, 3] + aff[:3, 2] * (data.shape[2] - 30)
    nibabel.save(nibabel.Nifti1Image(crop, aff), str(tmp_path / "top.nii"))
    lps = RAS2LPS @ aff
    labels = crop * 2  # the airway is label 2; a second "lung" label 1 elsewhere
    labels[:5, :5, :5] = 1
    nrrd.write(str(tmp_path / "top.seg.nrrd"), labels, {
        "space": "left-posterior-superior", "space directions": lps[:3, :3].T, "space origin": lps[:3, 3],
        "Segment0_Name": "lung", "Segment0_LabelValue": 1, "Segment1_Name": "Airway", "Segment1_LabelValue": 2})
    a = read_mesh(tmp_path / "top.nii")
    b = read_mesh(tmp_path / "top.seg.nrrd")
    assert a.frame == "RAS" and b.frame == "LPS"
    assert len(a.mesh.faces) == len(b.mesh.faces)
    np.testing.assert_allclose(np.sort((RAS2LPS[:3, :3] @ a.mesh.vertices.T).T, axis=0),
                               np.sort(b.mesh.vertices, axis=0), atol=1e-6)
    # without the segment names two labels are ambiguous: the message says how to choose
    nrrd.write(str(tmp_path / "two.nrrd"), labels, {"space": "left-posterior-superior",
                                                    "space directions": lps[:3, :3].T, "space origin": lps[:3, 3]})
    with pytest.raises(MeshError, match='"label": N'):
        read_mesh(tmp_path / "two.nrrd")
    assert len(read_mesh(tmp_path / "two.nrrd", label=2).mesh.faces) == len(b.mesh.faces)


@pytest.mark.parametrize("name,data", [
    ("cut.vtk", b"# vtk DataFile Version 3.0\nx\nBINARY\nDATASET POLYDATA\nPOINTS 10 float\n\x00\x01"),
    ("bad.vtp", b"<VTKFile type=\"PolyData\"><oops"),
    ("bad.vtu", b"\x00\x01\x02 not xml"),
    ("bad.nii.gz", b"\x1f\x8b not really gzip"),
    ("bad.nrrd", b"NRRD0004\ntype: nonsense\n"),
    ("bad.glb", b"glTF\x02\x00\x00\x00garbage"),
    ("bad.obj", b"v 1 2\nf 1 2 9\n"),
])
def test_damaged_files_are_one_line_mesh_errors(tmp_path, name, data):
    p = tmp_path / name
    p.write_bytes(data)
    with pytest.raises(MeshError) as ei:
        load_phantom(p)
    assert "\n" not in str(ei.value) and p.name in str(ei.value)
