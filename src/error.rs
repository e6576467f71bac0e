//! The library's error type: a typed [`Error`] whose variant is the kind of failure, carrying
//! the message with the context the library added on the way up ("reading X: tensor Y: shape …").
//!
//! The boundaries map the variants: the Python package raises `FileNotFoundError`, `OSError`,
//! `TypeError` or `ValueError` subclasses from them (python/), the CLI exits 1 for every kind (2
//! is clap's, for usage). `anyhow` stays in the binary and the Python crate; the library's
//! functions return [`Result`], and a binary's `?` turns an [`Error`] into an `anyhow::Error`
//! like any other `std::error::Error`.
//!
//! The idioms are anyhow's, so the code reads the same: [`Context`] adds a layer of context to a
//! `Result` or an `Option`, and `bail!` / `ensure!` / `err!` (crate-internal macros; another crate builds the same with
//! [`Error::invalid`]) raise an
//! [`ErrorKind::InvalidInput`] error from a format string.

use std::error::Error as StdError;
use std::fmt;
use std::io;

/// The library's `Result`.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// What kind of failure an error is, for the boundaries that must tell them apart. Every
/// error has exactly one.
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

/// A failure of the library, one variant per [`ErrorKind`]. Its `Display` is the whole chain,
/// outermost context first, joined by ": " (as `anyhow`'s `{:#}` prints one).
#[derive(Debug)]
pub enum Error {
    /// See [`ErrorKind::NotFound`].
    NotFound(Message),
    /// See [`ErrorKind::Io`].
    Io(Message),
    /// See [`ErrorKind::WrongType`].
    WrongType(Message),
    /// See [`ErrorKind::InvalidInput`].
    InvalidInput(Message),
}

/// An error's text: the innermost cause and the contexts added around it.
#[derive(Debug, Clone)]
pub struct Message {
    cause: String,
    /// innermost first: the order in which they were added
    contexts: Vec<String>,
}

impl Message {
    fn new(cause: String) -> Self {
        Message {
            cause,
            contexts: Vec::new(),
        }
    }
    /// The innermost cause, without the contexts around it.
    pub fn cause(&self) -> &str {
        &self.cause
    }
}

impl fmt::Display for Message {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for context in self.contexts.iter().rev() {
            write!(f, "{context}: ")?;
        }
        f.write_str(&self.cause)
    }
}

impl Error {
    /// An [`ErrorKind::InvalidInput`] error with this message.
    pub fn invalid(message: impl fmt::Display) -> Self {
        Error::InvalidInput(Message::new(message.to_string()))
    }

    /// An [`ErrorKind::WrongType`] error with this message.
    pub fn wrong_type(message: impl fmt::Display) -> Self {
        Error::WrongType(Message::new(message.to_string()))
    }

    /// An error of `kind` with this message.
    pub fn new(kind: ErrorKind, message: impl fmt::Display) -> Self {
        let message = Message::new(message.to_string());
        match kind {
            ErrorKind::NotFound => Error::NotFound(message),
            ErrorKind::Io => Error::Io(message),
            ErrorKind::WrongType => Error::WrongType(message),
            ErrorKind::InvalidInput => Error::InvalidInput(message),
        }
    }

    /// The kind of failure.
    pub fn kind(&self) -> ErrorKind {
        match self {
            Error::NotFound(_) => ErrorKind::NotFound,
            Error::Io(_) => ErrorKind::Io,
            Error::WrongType(_) => ErrorKind::WrongType,
            Error::InvalidInput(_) => ErrorKind::InvalidInput,
        }
    }

    /// The message: the innermost cause and its contexts.
    pub fn message(&self) -> &Message {
        match self {
            Error::NotFound(m) | Error::Io(m) | Error::WrongType(m) | Error::InvalidInput(m) => m,
        }
    }

    fn message_mut(&mut self) -> &mut Message {
        match self {
            Error::NotFound(m) | Error::Io(m) | Error::WrongType(m) | Error::InvalidInput(m) => m,
        }
    }

    /// This error with one more layer of context around it.
    pub fn context(mut self, context: impl fmt::Display) -> Self {
        self.message_mut().contexts.push(context.to_string());
        self
    }

    /// A foreign error and its chain of sources: the text is the chain joined by ": ", and the
    /// kind is the first one a cause in the chain says (an `io::Error`, or a library [`Error`]
    /// that a foreign error holds as its source).
    fn from_foreign(e: &(dyn StdError + 'static)) -> Self {
        let mut kind = None;
        let mut text = String::new();
        let mut cause: Option<&(dyn StdError + 'static)> = Some(e);
        while let Some(c) = cause {
            if kind.is_none() {
                if let Some(own) = c.downcast_ref::<Error>() {
                    kind = Some(own.kind());
                } else if let Some(io) = c.downcast_ref::<io::Error>() {
                    kind = Some(io_kind(io));
                }
            }
            let piece = c.to_string();
            // a wrapper whose Display already repeats its source's (thiserror's `{0}`) adds
            // nothing; anyhow's `{:#}` would print it twice
            if !text.ends_with(&piece) {
                if !text.is_empty() {
                    text.push_str(": ");
                }
                text.push_str(&piece);
            }
            cause = c.source();
        }
        Error::new(kind.unwrap_or(ErrorKind::InvalidInput), text)
    }
}

fn io_kind(e: &io::Error) -> ErrorKind {
    match e.kind() {
        io::ErrorKind::NotFound => ErrorKind::NotFound,
        _ => ErrorKind::Io,
    }
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        self.message().fmt(f)
    }
}

impl StdError for Error {}

/// `From` for the foreign error types the library's `?` meets. (A blanket impl over every
/// `std::error::Error` would include [`Error`] itself, which std's `From<T> for T` already is.)
macro_rules! from_foreign {
    ($($t:ty),+ $(,)?) => {$(
        impl From<$t> for Error {
            fn from(e: $t) -> Self {
                Error::from_foreign(&e)
            }
        }
    )+};
}
from_foreign!(
    // its kind is the first cause's, the io::Error itself: NotFound or Io
    io::Error,
    hdf5::Error,
    hdf5::types::StringError,
    ndarray::ShapeError,
    std::array::TryFromSliceError,
    serde_json::Error,
    safetensors::SafeTensorError,
    std::fmt::Error,
    std::num::ParseIntError,
    std::num::ParseFloatError,
    std::str::Utf8Error,
    std::string::FromUtf8Error,
    std::time::SystemTimeError,
    rayon::ThreadPoolBuildError,
);

impl From<candle_core::Error> for Error {
    fn from(e: candle_core::Error) -> Self {
        match e {
            // the message reads the same whatever RUST_BACKTRACE says: candle's backtrace
            // (printed by its Display) is left out
            candle_core::Error::WithBacktrace { inner, .. } => Error::from(*inner),
            // transparent in candle, so its chain would not show the io::Error's kind
            candle_core::Error::Io(io) => Error::from(io),
            other => Error::from_foreign(&other),
        }
    }
}

impl From<Box<dyn StdError + Send + Sync>> for Error {
    fn from(e: Box<dyn StdError + Send + Sync>) -> Self {
        Error::from_foreign(e.as_ref())
    }
}

/// Adds context to a failure on its way up, as anyhow's `Context` does: to a `Result` whose
/// error converts into [`Error`], and to an `Option` (whose `None` becomes an
/// [`ErrorKind::InvalidInput`] error saying the context).
pub trait Context<T> {
    /// Wrap the error in `context`.
    fn context<C: fmt::Display>(self, context: C) -> Result<T>;
    /// Wrap the error in the context `f` makes, only when there is an error.
    fn with_context<C: fmt::Display, F: FnOnce() -> C>(self, f: F) -> Result<T>;
}

impl<T, E: Into<Error>> Context<T> for std::result::Result<T, E> {
    fn context<C: fmt::Display>(self, context: C) -> Result<T> {
        self.map_err(|e| e.into().context(context))
    }
    fn with_context<C: fmt::Display, F: FnOnce() -> C>(self, f: F) -> Result<T> {
        self.map_err(|e| e.into().context(f()))
    }
}

impl<T> Context<T> for Option<T> {
    fn context<C: fmt::Display>(self, context: C) -> Result<T> {
        self.ok_or_else(|| Error::invalid(context))
    }
    fn with_context<C: fmt::Display, F: FnOnce() -> C>(self, f: F) -> Result<T> {
        self.ok_or_else(|| Error::invalid(f()))
    }
}

/// An [`ErrorKind::InvalidInput`] [`Error`] from a format string.
macro_rules! err {
    ($($arg:tt)+) => {
        $crate::error::Error::invalid(format!($($arg)+))
    };
}

/// `return Err(err!(..))`.
macro_rules! bail {
    ($($arg:tt)+) => {
        return Err($crate::error::err!($($arg)+).into())
    };
}

/// [`bail!`] unless `cond` holds.
macro_rules! ensure {
    ($cond:expr, $($arg:tt)+) => {
        // `if cond {} else`, not `if !cond`: clippy reads a negated float comparison at the
        // call site as a hard-to-read one
        if $cond {
        } else {
            $crate::error::bail!($($arg)+)
        }
    };
}
pub(crate) use {bail, ensure, err};

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_kind_survives_the_context_chain() {
        let missing = std::fs::read("/nonexistent/ljepa/file")
            .context("a context")
            .context("another");
        let missing = missing.unwrap_err();
        assert_eq!(missing.kind(), ErrorKind::NotFound);
        assert!(matches!(missing, Error::NotFound(_)));
        let dir = std::env::temp_dir();
        let not_a_file = std::fs::read(&dir).context("reading a folder");
        assert_eq!(not_a_file.unwrap_err().kind(), ErrorKind::Io);
        let typed = Err::<(), _>(Error::wrong_type("u8")).context("slots");
        assert_eq!(typed.unwrap_err().kind(), ErrorKind::WrongType);
        assert_eq!(err!("shape {}", 3).kind(), ErrorKind::InvalidInput);
    }

    #[test]
    fn the_message_reads_outermost_first() {
        let e = Err::<(), _>(err!("tensor x has shape [2]"))
            .context("reading f.safetensors")
            .context("loading the encoder")
            .unwrap_err();
        assert_eq!(
            e.to_string(),
            "loading the encoder: reading f.safetensors: tensor x has shape [2]"
        );
        assert_eq!(e.message().cause(), "tensor x has shape [2]");
        let none: Option<u8> = None;
        assert_eq!(
            none.context("no frames").unwrap_err().to_string(),
            "no frames"
        );
    }

    #[test]
    fn a_candle_error_keeps_its_io_kind_and_drops_its_backtrace() {
        let io = candle_core::Error::from(io::Error::new(io::ErrorKind::NotFound, "gone"));
        let e = Error::from(io).context("reading x.safetensors");
        assert_eq!(e.kind(), ErrorKind::NotFound);
        assert!(e.to_string().starts_with("reading x.safetensors: "), "{e}");
        assert!(e.to_string().contains("gone"), "{e}");
        let shape = candle_core::Error::Msg("shape mismatch".into());
        assert_eq!(Error::from(shape).kind(), ErrorKind::InvalidInput);
        // a backtrace candle recorded stays out of the message
        let traced = candle_core::Error::Msg("no such dim".into()).bt();
        assert_eq!(Error::from(traced).to_string(), "no such dim");
    }
}
