//! Reduced models to download: fragment meshes moved into a solution's pose, as binary STL
//! (3D printing) or binary PLY, encoded on a blocking thread and streamed to the client in
//! chunks so a large model never sits whole in memory twice.

use boneset_engine::geometry::from_rows;
use boneset_engine::result::Matrix4Rows;
use boneset_engine::Mesh;
use boneset_io::{write_mesh, MeshFormat};
use futures_util::Stream;
use std::io::{self, Write};
use tokio::sync::mpsc;

/// Bytes per streamed chunk.
const CHUNK: usize = 64 * 1024;

/// A download format of a reduced model.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ModelFormat {
    /// Binary STL (`f32`, little-endian).
    Stl,
    /// Binary little-endian PLY (`f32` vertices, `int` indices).
    Ply,
}

impl ModelFormat {
    /// The file extension.
    pub fn extension(self) -> &'static str {
        match self {
            ModelFormat::Stl => "stl",
            ModelFormat::Ply => "ply",
        }
    }

    /// The media type (`model/stl` is registered; PLY has none).
    pub fn content_type(self) -> &'static str {
        match self {
            ModelFormat::Stl => "model/stl",
            ModelFormat::Ply => "application/octet-stream",
        }
    }

    fn mesh_format(self) -> MeshFormat {
        match self {
            ModelFormat::Stl => MeshFormat::StlBinary,
            ModelFormat::Ply => MeshFormat::PlyBinaryLittleEndian,
        }
    }

    /// The exact body size when it is known before encoding (binary STL: 84 + 50 per
    /// triangle).
    pub fn content_length(self, mesh: &Mesh) -> Option<u64> {
        match self {
            ModelFormat::Stl => Some(84 + 50 * mesh.triangles.len() as u64),
            ModelFormat::Ply => None,
        }
    }
}

/// `mesh` moved by the row-major rigid transform `t`.
pub fn posed(mesh: &Mesh, t: &Matrix4Rows) -> Mesh {
    let t = from_rows(t);
    Mesh {
        vertices: mesh.vertices.iter().map(|p| t * p).collect(),
        triangles: mesh.triangles.clone(),
    }
}

/// Several posed meshes as one (the whole reduced model).
pub fn merged(parts: impl IntoIterator<Item = Mesh>) -> Mesh {
    let mut out = Mesh::default();
    for m in parts {
        let off = out.vertices.len() as u32;
        out.vertices.extend(m.vertices);
        out.triangles
            .extend(m.triangles.into_iter().map(|t| t.map(|i| i + off)));
    }
    out
}

/// A `Write` that hands fixed-size chunks to the response body; a client that went away
/// makes the next write fail, which stops the encoder.
struct ChunkWriter {
    tx: mpsc::Sender<io::Result<Vec<u8>>>,
    buf: Vec<u8>,
}

impl ChunkWriter {
    fn send(&mut self) -> io::Result<()> {
        if self.buf.is_empty() {
            return Ok(());
        }
        let chunk = std::mem::replace(&mut self.buf, Vec::with_capacity(CHUNK));
        self.tx
            .blocking_send(Ok(chunk))
            .map_err(|_| io::Error::new(io::ErrorKind::BrokenPipe, "the client went away"))
    }
}

impl Write for ChunkWriter {
    fn write(&mut self, data: &[u8]) -> io::Result<usize> {
        self.buf.extend_from_slice(data);
        if self.buf.len() >= CHUNK {
            self.send()?;
        }
        Ok(data.len())
    }

    fn flush(&mut self) -> io::Result<()> {
        self.send()
    }
}

/// The file of `mesh` in `format` as a stream of chunks (a response body), encoded on a
/// blocking thread as it is taken.
pub fn stream(mesh: Mesh, format: ModelFormat) -> impl Stream<Item = io::Result<Vec<u8>>> {
    let (tx, mut rx) = mpsc::channel::<io::Result<Vec<u8>>>(4);
    tokio::task::spawn_blocking(move || {
        let mut w = ChunkWriter {
            tx: tx.clone(),
            buf: Vec::with_capacity(CHUNK),
        };
        let r = write_mesh(&mut w, &mesh, format.mesh_format()).and_then(|()| w.flush());
        if let Err(e) = r {
            if e.kind() != io::ErrorKind::BrokenPipe {
                tracing::error!(error = %e, "model encoding failed");
                // The body ends with an error: the client sees a broken transfer, not a
                // truncated file it could take for whole.
                let _ = tx.blocking_send(Err(e));
            }
        }
    });
    futures_util::stream::poll_fn(move |cx| rx.poll_recv(cx))
}
