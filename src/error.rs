//! What kind of failure an error is, for the boundaries that must tell them apart: the Python
//! package raises `FileNotFoundError`, `ValueError`, `TypeError` or `OSError` subclasses from
//! it (python/), the CLI exits 1 for every kind (2 is clap's, for usage).
//!
//! The library's functions return `anyhow::Error` with the file and the problem in the message;
//! the kind is read off the chain of causes, so a message never has to be parsed.

use std::io;

/// The kinds the boundaries map. Every error has exactly one.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ErrorKind {
    /// A file or folder that was named does not exist.
    NotFound,
    /// The operating system refused a read or write (permissions, a full disk, a folder where
    /// a file was expected …).
    Io,
    /// An input of the wrong element type (a u8 image where f32 slots are expected).
    WrongType,
    /// Everything else: a value, shape, configuration or file content that does not fit
    /// (wrong shapes, NaN, a truncated or foreign file, options out of range).
    InvalidInput,
}

/// An error raised for an input of the wrong element type; [`kind`] reports it as
/// [`ErrorKind::WrongType`].
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct WrongType(pub String);

/// The kind of `e`, from the first cause in its chain that says one.
pub fn kind(e: &anyhow::Error) -> ErrorKind {
    for cause in e.chain() {
        if cause.downcast_ref::<WrongType>().is_some() {
            return ErrorKind::WrongType;
        }
        if let Some(io) = cause.downcast_ref::<io::Error>() {
            return match io.kind() {
                io::ErrorKind::NotFound => ErrorKind::NotFound,
                _ => ErrorKind::Io,
            };
        }
    }
    ErrorKind::InvalidInput
}

#[cfg(test)]
mod tests {
    use super::*;
    use anyhow::Context;

    #[test]
    fn the_kind_is_read_through_the_context_chain() {
        let missing = std::fs::read("/nonexistent/ljepa/file")
            .context("a context")
            .context("another");
        assert_eq!(kind(&missing.unwrap_err()), ErrorKind::NotFound);
        let dir = std::env::temp_dir();
        let not_a_file = std::fs::read(&dir).context("reading a folder");
        assert_eq!(kind(&not_a_file.unwrap_err()), ErrorKind::Io);
        let typed = anyhow::Error::new(WrongType("u8".into())).context("slots");
        assert_eq!(kind(&typed), ErrorKind::WrongType);
        assert_eq!(kind(&anyhow::anyhow!("shape")), ErrorKind::InvalidInput);
    }
}
