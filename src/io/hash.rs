//! Input hashes: the SHA-256 every report and checkpoint records of the files it read.

use std::fs;
use std::io::Read;
use std::path::Path;

use crate::error::{Context, Result};
use sha2::{Digest, Sha256};

pub(crate) fn file_label(path: &Path) -> String {
    path.file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default()
}

/// SHA-256 of a file's bytes, hex encoded (recorded in every report and checkpoint).
pub fn sha256_file(path: &Path) -> Result<String> {
    let mut f = fs::File::open(path).with_context(|| format!("{}: cannot open", path.display()))?;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = f
            .read(&mut buf)
            .with_context(|| format!("{}: read failed", path.display()))?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
    }
    Ok(hex(&h.finalize()))
}

/// SHA-256 of bytes held in memory: the fingerprint of one frame or one action sequence, by which
/// the split manifest's leak check (`data::splits`) recognises a demo in two roles.
pub fn sha256_bytes(bytes: &[u8]) -> [u8; 32] {
    Sha256::digest(bytes).into()
}

/// Lower-case hexadecimal of `bytes`, two digits per byte (how digests are written into metadata
/// and manifests).
pub fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}
