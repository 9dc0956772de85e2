//! Exports of results: the binary glTF scene of a solution.

pub mod gltf;
