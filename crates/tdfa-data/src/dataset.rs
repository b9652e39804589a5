//! A dataset directory: `manifest.toml` and, per sequence,
//! `sequences/<name>/scans.bin`, `poses.csv` and optionally
//! `ego_velocity.csv`.

use std::path::{Path, PathBuf};

use tdfa_radar::RadarScan;

use crate::csv::{read_ego_velocities, read_poses, write_ego_velocities, write_poses};
use crate::error::{Error, Result};
use crate::manifest::{Manifest, SequenceInfo};
use crate::pose::Pose;
use crate::scanfile::{ScanFile, read_scan_file, write_scan_file};

/// One sequence in memory.
#[derive(Debug, Clone, PartialEq)]
pub struct Sequence {
    /// Its manifest entry.
    pub info: SequenceInfo,
    /// The scans, in time order.
    pub scans: Vec<RadarScan>,
    /// One pose per scan.
    pub poses: Vec<Pose>,
    /// The radar's ground-truth ego-velocity per scan, if known.
    pub ego_velocity: Option<Vec<[f64; 3]>>,
    /// One label byte per point per scan, if known (`tdfa_radar::PointLabel` values).
    pub labels: Option<Vec<Vec<u8>>>,
}

impl Sequence {
    /// Its manifest entry and poses, as the protocol and the tuple sampler
    /// take them.
    pub fn poses_view(&self) -> crate::SequencePoses<'_> {
        crate::SequencePoses {
            info: &self.info,
            poses: &self.poses,
        }
    }

    /// Its manifest entry as written: the counts and flags from the data.
    pub fn stored_info(&self) -> SequenceInfo {
        SequenceInfo {
            scans: self.scans.len(),
            ego_velocity: self.ego_velocity.is_some(),
            labels: self.labels.is_some(),
            ..self.info.clone()
        }
    }

    /// Checks that the per-scan arrays agree.
    pub fn validate(&self) -> Result<()> {
        let n = self.scans.len();
        let name = &self.info.name;
        if self.poses.len() != n {
            return Err(Error::invalid(format!(
                "{name}: {} poses for {n} scans",
                self.poses.len()
            )));
        }
        if let Some(e) = &self.ego_velocity
            && e.len() != n
        {
            return Err(Error::invalid(format!(
                "{name}: {} ego-velocities for {n} scans",
                e.len()
            )));
        }
        if let Some(l) = &self.labels
            && l.len() != n
        {
            return Err(Error::invalid(format!(
                "{name}: {} label arrays for {n} scans",
                l.len()
            )));
        }
        Ok(())
    }
}

/// Checks that the scan file of the sequence folder `dir` holds as many
/// scans as its manifest entry says (its header and index only).
pub(crate) fn check_scan_count(dir: &Path, info: &SequenceInfo) -> Result<()> {
    let scans = dir.join("scans.bin");
    let found = ScanFile::open(&scans)?.len();
    if found != info.scans {
        return Err(Error::corrupt(
            &scans,
            0,
            format!("{found} scans, the manifest says {}", info.scans),
        ));
    }
    Ok(())
}

/// An open dataset.
#[derive(Debug, Clone)]
pub struct Dataset {
    root: PathBuf,
    manifest: Manifest,
}

impl Dataset {
    /// Opens the dataset at `root`, reading its manifest. A file, or a
    /// folder without `manifest.toml`, is an error that says so.
    pub fn open(root: impl Into<PathBuf>) -> Result<Self> {
        let root = root.into();
        if root.is_file() {
            return Err(Error::invalid(format!(
                "{} is a file, not a dataset folder (a folder with manifest.toml)",
                root.display()
            )));
        }
        let path = root.join("manifest.toml");
        if root.is_dir() && !path.exists() {
            return Err(Error::invalid(format!(
                "{} is not a dataset: it has no manifest.toml",
                root.display()
            )));
        }
        let manifest = Manifest::read(&path)?;
        Ok(Self { root, manifest })
    }

    /// Writes a dataset: every sequence's files, then the manifest last, so
    /// that a dataset with a manifest is complete. Each file is written
    /// atomically.
    pub fn write(
        root: impl Into<PathBuf>,
        mut manifest: Manifest,
        sequences: &[Sequence],
    ) -> Result<Self> {
        let root = root.into();
        manifest.sequences = sequences.iter().map(Sequence::stored_info).collect();
        manifest.validate(&root.join("manifest.toml"))?;
        for seq in sequences {
            Self::write_sequence(&root, seq)?;
        }
        Self::commit(root, manifest)
    }

    /// Writes one sequence's files under `root` (each atomically) and
    /// returns its manifest entry; the dataset does not list it until a
    /// manifest that does is written ([`Dataset::commit`]). Sequences of
    /// distinct names may be written in parallel.
    pub fn write_sequence(root: &Path, seq: &Sequence) -> Result<SequenceInfo> {
        seq.validate()?;
        let dir = root.join("sequences").join(&seq.info.name);
        write_scan_file(&dir.join("scans.bin"), &seq.scans, seq.labels.as_deref())?;
        write_poses(&dir.join("poses.csv"), &seq.poses)?;
        if let Some(e) = &seq.ego_velocity {
            let rows: Vec<(f64, [f64; 3])> = seq
                .scans
                .iter()
                .map(|s| s.timestamp_secs())
                .zip(e.iter().copied())
                .collect();
            write_ego_velocities(&dir.join("ego_velocity.csv"), &rows)?;
        }
        Ok(seq.stored_info())
    }

    /// Writes `manifest` (validated, atomically) as the manifest of the
    /// sequences already written under `root`: the last step of a write,
    /// after which the dataset is complete. Every listed sequence's scan
    /// file must be there and hold the listed number of scans.
    pub fn commit(root: impl Into<PathBuf>, manifest: Manifest) -> Result<Self> {
        let root = root.into();
        let path = root.join("manifest.toml");
        manifest.validate(&path)?;
        for s in &manifest.sequences {
            check_scan_count(&root.join("sequences").join(&s.name), s)?;
        }
        manifest.write(&path)?;
        Ok(Self { root, manifest })
    }

    /// The folder.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// The manifest.
    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    fn dir(&self, name: &str) -> PathBuf {
        self.root.join("sequences").join(name)
    }

    /// Opens a sequence's scan file for random access.
    pub fn scan_file(&self, name: &str) -> Result<ScanFile> {
        self.manifest.sequence(name)?;
        ScanFile::open(&self.dir(name).join("scans.bin"))
    }

    /// A sequence's poses.
    pub fn poses(&self, name: &str) -> Result<Vec<Pose>> {
        self.manifest.sequence(name)?;
        read_poses(&self.dir(name).join("poses.csv"))
    }

    /// A sequence's ground-truth ego-velocities (one a scan), or `None`
    /// where it has none; its scans are not read.
    pub fn ego_velocities(&self, name: &str) -> Result<Option<Vec<[f64; 3]>>> {
        if !self.manifest.sequence(name)?.ego_velocity {
            return Ok(None);
        }
        let rows = read_ego_velocities(&self.dir(name).join("ego_velocity.csv"))?;
        Ok(Some(rows.into_iter().map(|(_, v)| v).collect()))
    }

    /// Reads a whole sequence and checks it against the manifest: the same
    /// number of scans, poses (and ego-velocities) everywhere.
    pub fn read_sequence(&self, name: &str) -> Result<Sequence> {
        let info = self.manifest.sequence(name)?.clone();
        let dir = self.dir(name);
        let scans_path = dir.join("scans.bin");
        let stored = read_scan_file(&scans_path)?;
        let mismatch = |path: &Path, what: String| Error::Corrupt {
            path: path.to_path_buf(),
            offset: 0,
            what,
        };
        if stored.len() != info.scans {
            return Err(mismatch(
                &scans_path,
                format!("{} scans, the manifest says {}", stored.len(), info.scans),
            ));
        }
        let poses_path = dir.join("poses.csv");
        let poses = read_poses(&poses_path)?;
        if poses.len() != stored.len() {
            return Err(mismatch(
                &poses_path,
                format!("{} poses for {} scans", poses.len(), stored.len()),
            ));
        }
        let ego_velocity = if info.ego_velocity {
            let path = dir.join("ego_velocity.csv");
            let rows = read_ego_velocities(&path)?;
            if rows.len() != stored.len() {
                return Err(mismatch(
                    &path,
                    format!("{} rows for {} scans", rows.len(), stored.len()),
                ));
            }
            Some(rows.into_iter().map(|(_, v)| v).collect())
        } else {
            None
        };
        if info.labels && stored.iter().any(|s| s.labels.is_none()) {
            return Err(mismatch(
                &scans_path,
                "the manifest says labels, the file has none".into(),
            ));
        }
        let labels = info.labels.then(|| {
            stored
                .iter()
                .map(|s| s.labels.clone().unwrap_or_default())
                .collect()
        });
        let scans = stored.into_iter().map(|s| s.scan).collect();
        Ok(Sequence {
            info,
            scans,
            poses,
            ego_velocity,
            labels,
        })
    }
}
