//! Exports of results: the binary glTF scene of a solution and its reduced model (STL, PLY).

pub mod gltf;
pub mod mesh;
