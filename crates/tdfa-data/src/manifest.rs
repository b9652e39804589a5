//! `manifest.toml`: what a dataset holds. Unknown keys and wrong types are
//! errors that name them.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::fsutil::{read, write_atomic};

/// The manifest format version this build reads and writes.
pub const MANIFEST_VERSION: u32 = 1;

/// The radar that recorded the dataset.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SensorInfo {
    /// A name for people.
    pub name: String,
    /// Full azimuth field of view (degrees).
    pub azimuth_fov_deg: f64,
    /// Full elevation field of view (degrees).
    pub elevation_fov_deg: f64,
    /// Maximum range (metres).
    pub max_range_m: f64,
}

/// One sequence: a traversal of a scenario.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SequenceInfo {
    /// The name, `scenario-traversal` (e.g. `1-2`); also its folder under
    /// `sequences/`.
    pub name: String,
    /// The place (a town, a route) it belongs to.
    pub scenario: u32,
    /// Which traversal of the scenario, earliest first.
    pub traversal: u32,
    /// Number of scans.
    pub scans: usize,
    /// Whether `ego_velocity.csv` is present.
    #[serde(default)]
    pub ego_velocity: bool,
    /// Whether points carry labels in `scans.bin`.
    #[serde(default)]
    pub labels: bool,
}

/// The whole manifest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    /// Must be [`MANIFEST_VERSION`].
    pub format_version: u32,
    /// A name for people.
    pub name: String,
    /// Nominal scan rate (Hz), used only where timestamps are missing.
    pub frame_rate_hz: f64,
    /// The sequences that train; the rest are only evaluated.
    #[serde(default)]
    pub train: Vec<String>,
    /// Scenarios whose traversals are never queried (a training town).
    #[serde(default)]
    pub train_only_scenarios: Vec<u32>,
    /// The validation split: sequences whose queries pick the best
    /// checkpoint and any tuned setting, and that the test sets never
    /// hold (a validation town's later traversals, or a held-out
    /// traversal of a training town). Empty: no split, and training
    /// validates on the test queries (and says so).
    #[serde(default)]
    pub validation: Vec<String>,
    /// Reversed traversals: query sequences that drive their database's
    /// roads the other way. A forward-looking radar sees another scene
    /// there, so they are a stress set, scored in their own column
    /// (`reverse`) and never pooled into "All" (DESIGN.md).
    #[serde(default)]
    pub reverse: Vec<String>,
    /// The sensor.
    pub sensor: SensorInfo,
    /// The sequences.
    pub sequences: Vec<SequenceInfo>,
}

impl Manifest {
    /// Checks that names are unique and well-formed, references resolve and
    /// numbers are sane.
    pub fn validate(&self, path: &Path) -> Result<()> {
        let bad = |what: String| Error::Manifest {
            path: path.to_path_buf(),
            what,
        };
        if self.format_version != MANIFEST_VERSION {
            return Err(Error::Version {
                path: path.to_path_buf(),
                found: self.format_version,
                supported: MANIFEST_VERSION,
            });
        }
        if !(self.frame_rate_hz.is_finite() && self.frame_rate_hz > 0.0) {
            return Err(bad(format!(
                "frame_rate_hz {} is not positive",
                self.frame_rate_hz
            )));
        }
        let mut names = std::collections::BTreeSet::new();
        for s in &self.sequences {
            let ok = !s.name.is_empty()
                && s.name
                    .chars()
                    .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_');
            if !ok {
                return Err(bad(format!(
                    "sequence name `{}` is not [A-Za-z0-9_-]+",
                    s.name
                )));
            }
            if !names.insert(s.name.as_str()) {
                return Err(bad(format!("sequence `{}` is listed twice", s.name)));
            }
        }
        for t in &self.train {
            if !names.contains(t.as_str()) {
                return Err(bad(format!("train lists `{t}`, which is not a sequence")));
            }
        }
        let mut validation = std::collections::BTreeSet::new();
        for v in &self.validation {
            if !names.contains(v.as_str()) {
                return Err(bad(format!(
                    "validation lists `{v}`, which is not a sequence"
                )));
            }
            if !validation.insert(v.as_str()) {
                return Err(bad(format!("validation lists `{v}` twice")));
            }
            if self.train.contains(v) {
                return Err(bad(format!(
                    "`{v}` is listed in both train and validation: the splits must be disjoint"
                )));
            }
        }
        let mut reverse = std::collections::BTreeSet::new();
        for r in &self.reverse {
            if !names.contains(r.as_str()) {
                return Err(bad(format!("reverse lists `{r}`, which is not a sequence")));
            }
            if !reverse.insert(r.as_str()) {
                return Err(bad(format!("reverse lists `{r}` twice")));
            }
        }
        Ok(())
    }

    /// Reads and validates a manifest.
    pub fn read(path: &Path) -> Result<Self> {
        let bytes = read(path)?;
        let text = std::str::from_utf8(&bytes)
            .map_err(|e| Error::corrupt(path, e.valid_up_to() as u64, "not UTF-8"))?;
        let m: Manifest = toml::from_str(text).map_err(|e| Error::Manifest {
            path: path.to_path_buf(),
            what: e.to_string(),
        })?;
        m.validate(path)?;
        Ok(m)
    }

    /// Writes the manifest atomically.
    pub fn write(&self, path: &Path) -> Result<()> {
        self.validate(path)?;
        let text = toml::to_string_pretty(self).map_err(|e| Error::invalid(e.to_string()))?;
        write_atomic(path, text.as_bytes())
    }

    /// Whether `name` is in the validation split.
    pub fn is_validation(&self, name: &str) -> bool {
        self.validation.iter().any(|v| v == name)
    }

    /// Whether `name` is a reversed traversal (the `reverse` stress set).
    pub fn is_reverse(&self, name: &str) -> bool {
        self.reverse.iter().any(|r| r == name)
    }

    /// The test split of this manifest: every query sequence but the
    /// validation split's, the reversed ones scored apart.
    pub fn test_split(&self) -> crate::Split<'_> {
        crate::Split::Test {
            validation: &self.validation,
            reverse: &self.reverse,
        }
    }

    /// The sequence called `name`.
    pub fn sequence(&self, name: &str) -> Result<&SequenceInfo> {
        self.sequences
            .iter()
            .find(|s| s.name == name)
            .ok_or_else(|| Error::UnknownSequence { name: name.into() })
    }
}
