//! Reading a file of bounded size, shared by the case directory loader and the mesh file
//! reader: the size is checked before anything is allocated.

use std::io::Read;
use std::path::Path;

/// Why [`read_bounded`] read nothing.
pub(crate) enum ReadError {
    /// The file could not be opened or read, or is not a regular file.
    Io(std::io::Error),
    /// The file holds more bytes than allowed (its size, as far as it was read).
    TooLarge(u64),
}

/// Read a regular file of at most `max` bytes, checking the size before reading (and while
/// reading, in case the file grows).
pub(crate) fn read_bounded(path: &Path, max: u64) -> Result<Vec<u8>, ReadError> {
    let file = std::fs::File::open(path).map_err(ReadError::Io)?;
    let meta = file.metadata().map_err(ReadError::Io)?;
    if !meta.is_file() {
        return Err(ReadError::Io(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            "not a regular file",
        )));
    }
    if meta.len() > max {
        return Err(ReadError::TooLarge(meta.len()));
    }
    let mut out = Vec::with_capacity(meta.len() as usize);
    file.take(max.saturating_add(1))
        .read_to_end(&mut out)
        .map_err(ReadError::Io)?;
    if out.len() as u64 > max {
        return Err(ReadError::TooLarge(out.len() as u64));
    }
    Ok(out)
}
