//! Exports of results: the binary glTF scene of a solution, its reduced model (STL, PLY) and
//! its DICOM series.

pub mod dicom;
pub mod gltf;
pub mod mesh;
