//! The horizons a report or a figure reads: parsed and checked once, where a value enters the
//! program (a CLI flag, a Python argument), so that the code below takes a list that is known to
//! be valid and never checks it again.

use std::fmt;
use std::str::FromStr;

use serde::Serialize;

/// Horizons k (predicted frames), in the order given: at least one, each ≥ 1, none twice. A
/// report's columns and a figure's columns follow this order.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
#[serde(transparent)]
pub struct Horizons(Vec<usize>);

/// Why a list of horizons was refused (the message names the flag: `--horizons`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum HorizonsError {
    /// The list was empty.
    Empty,
    /// A horizon was 0 (a horizon counts predicted frames, so it starts at 1).
    Zero,
    /// This horizon was listed more than once.
    Twice(usize),
    /// This entry of a comma-separated list is not a whole number.
    NotANumber(String),
}

impl fmt::Display for HorizonsError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Empty => write!(f, "--horizons lists no horizon"),
            Self::Zero => write!(
                f,
                "--horizons must be ≥ 1 (a horizon counts predicted frames)"
            ),
            Self::Twice(k) => write!(f, "--horizons lists {k} twice"),
            Self::NotANumber(s) => write!(f, "--horizons: {s:?} is not a whole number of frames"),
        }
    }
}

impl std::error::Error for HorizonsError {}

impl From<HorizonsError> for crate::error::Error {
    fn from(e: HorizonsError) -> Self {
        crate::error::Error::invalid(e)
    }
}

impl Horizons {
    /// Checks `ks` (non-empty, each ≥ 1, none twice) and keeps its order.
    pub fn new(ks: Vec<usize>) -> Result<Self, HorizonsError> {
        if ks.is_empty() {
            return Err(HorizonsError::Empty);
        }
        if ks.contains(&0) {
            return Err(HorizonsError::Zero);
        }
        if let Some((_, &k)) = ks.iter().enumerate().find(|(i, k)| ks[..*i].contains(k)) {
            return Err(HorizonsError::Twice(k));
        }
        Ok(Self(ks))
    }

    /// The longest horizon: how far every rollout must go.
    pub fn max(&self) -> usize {
        *self.0.iter().max().expect("never empty")
    }

    /// The horizons in the order given.
    pub fn as_slice(&self) -> &[usize] {
        &self.0
    }

    /// Iterates the horizons in the order given.
    pub fn iter(&self) -> std::slice::Iter<'_, usize> {
        self.0.iter()
    }

    /// How many horizons (≥ 1).
    pub fn len(&self) -> usize {
        self.0.len()
    }

    /// Never true (a `Horizons` holds at least one horizon); for clippy's `len` convention.
    pub fn is_empty(&self) -> bool {
        false
    }
}

/// `1,3,5,10`: the CLI's form.
impl FromStr for Horizons {
    type Err = HorizonsError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let ks = s
            .split(',')
            .map(|p| {
                p.trim()
                    .parse::<usize>()
                    .map_err(|_| HorizonsError::NotANumber(p.trim().to_string()))
            })
            .collect::<Result<Vec<_>, _>>()?;
        Self::new(ks)
    }
}

impl fmt::Display for Horizons {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let parts: Vec<String> = self.0.iter().map(|k| k.to_string()).collect();
        write!(f, "{}", parts.join(","))
    }
}

impl<'a> IntoIterator for &'a Horizons {
    type Item = &'a usize;
    type IntoIter = std::slice::Iter<'a, usize>;
    fn into_iter(self) -> Self::IntoIter {
        self.0.iter()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn horizons_keep_their_order_and_refuse_empty_zero_twice_and_words() {
        let h: Horizons = "5,1,10".parse().unwrap();
        assert_eq!(h.as_slice(), &[5, 1, 10]);
        assert_eq!(h.max(), 10);
        assert_eq!(h.to_string(), "5,1,10");
        assert_eq!(serde_json::to_string(&h).unwrap(), "[5,1,10]");
        assert_eq!(Horizons::new(vec![]), Err(HorizonsError::Empty));
        assert_eq!("1,0".parse::<Horizons>(), Err(HorizonsError::Zero));
        assert_eq!("3,1,3".parse::<Horizons>(), Err(HorizonsError::Twice(3)));
        assert!(matches!("1,x".parse::<Horizons>(), Err(HorizonsError::NotANumber(s)) if s == "x"));
        assert!("1,3,3"
            .parse::<Horizons>()
            .unwrap_err()
            .to_string()
            .contains("--horizons lists 3 twice"));
    }
}
