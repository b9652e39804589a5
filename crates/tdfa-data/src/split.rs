//! The evaluation protocol (DESIGN.md, after AutoPlace and TransLoc4D): for
//! each scenario the earliest traversal is the database and the later ones
//! are queries, one set per query sequence (`1-2`, `3-3`, ... as in the
//! paper's tables); a query's positives are the database frames of its
//! scenario within a radius (5 m); queries with none are left out and
//! counted. "All" mixes every scenario's database and every forward
//! query. Reversed traversals (the manifest's `reverse`) are pooled into
//! a set of their own, [`REVERSE_SET`], against All's database, and never
//! into "All". A manifest's validation split ([`Split`]) is scored apart
//! from the test sets and never mixed into them.

use crate::manifest::SequenceInfo;
use crate::places::PositionIndex;
use crate::pose::Pose;

/// The name of the set that pools every test query and database.
pub const ALL_SET: &str = "All";

/// The name of the set that pools the reversed traversals' queries
/// against All's database: the stress column.
pub const REVERSE_SET: &str = "reverse";

/// A frame of a dataset: a sequence (by position in the list given) and a
/// scan in it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct FrameRef {
    /// Index of the sequence in the list the split was built from.
    pub sequence: usize,
    /// Index of the scan in that sequence.
    pub scan: usize,
}

/// A sequence's description and poses, which is all a split needs.
#[derive(Debug, Clone, Copy)]
pub struct SequencePoses<'a> {
    /// The manifest entry.
    pub info: &'a SequenceInfo,
    /// One pose per scan.
    pub poses: &'a [Pose],
}

/// Radii of the protocol.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Radii {
    /// A database frame within this distance (m) is a true match.
    pub positive_m: f64,
    /// Frames beyond this distance (m) are negatives for training.
    pub negative_m: f64,
}

impl Default for Radii {
    fn default() -> Self {
        Self {
            positive_m: 5.0,
            negative_m: 10.0,
        }
    }
}

/// One query with its true matches.
#[derive(Debug, Clone, PartialEq)]
pub struct Query {
    /// The query frame.
    pub frame: FrameRef,
    /// Its scenario.
    pub scenario: u32,
    /// Indices into [`EvalSet::database`] within the positive radius, nearest first.
    pub positives: Vec<usize>,
    /// Whether the nearest database frame faces the same way (heading
    /// difference under 90 deg) as the query.
    pub same_direction: bool,
}

/// A database and its queries.
#[derive(Debug, Clone, PartialEq)]
pub struct EvalSet {
    /// What this set is: the query sequence's name, [`ALL_SET`] or
    /// [`REVERSE_SET`].
    pub name: String,
    /// Database frames.
    pub database: Vec<FrameRef>,
    /// The scenario of each database frame.
    pub database_scenario: Vec<u32>,
    /// Queries with at least one positive.
    pub queries: Vec<Query>,
    /// Queries with no database frame within the radius, left out.
    pub left_out: usize,
}

impl EvalSet {
    /// Whether it pools several query sequences ([`ALL_SET`],
    /// [`REVERSE_SET`]) rather than scoring one.
    pub fn is_pool(&self) -> bool {
        self.name == ALL_SET || self.name == REVERSE_SET
    }
}

/// Which query sequences a set of evaluation sets scores: the test sets
/// or the validation split of a manifest (its `validation` list).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Split<'a> {
    /// Every query sequence except these validation sequences, never in
    /// a train-only scenario. A scenario whose every query sequence is in
    /// the validation split is left out whole (its database too).
    Test {
        /// The validation split (empty: every query sequence is a test set).
        validation: &'a [String],
        /// Reversed traversals: scored together in [`REVERSE_SET`], not
        /// one by one and not in "All".
        reverse: &'a [String],
    },
    /// Only these sequences' queries, against their scenarios' databases;
    /// a train-only scenario's held-out traversal included.
    Validation(&'a [String]),
}

impl Split<'_> {
    /// The test sets of a dataset without a validation split.
    pub const ALL_TESTS: Split<'static> = Split::Test {
        validation: &[],
        reverse: &[],
    };

    /// Whether `info` is a reversed traversal of the test split.
    fn reversed(&self, info: &SequenceInfo) -> bool {
        matches!(self, Split::Test { reverse, .. } if reverse.contains(&info.name))
    }

    fn queries(&self, info: &SequenceInfo, train_only_scenarios: &[u32]) -> bool {
        match self {
            Split::Test { validation, .. } => {
                !train_only_scenarios.contains(&info.scenario) && !validation.contains(&info.name)
            }
            Split::Validation(names) => names.contains(&info.name),
        }
    }
}

/// Builds one set per query sequence and "All". Sequences of
/// `train_only_scenarios` are skipped. The same as [`split_sets`] with
/// [`Split::ALL_TESTS`].
pub fn evaluation_sets(
    sequences: &[SequencePoses<'_>],
    train_only_scenarios: &[u32],
    radii: Radii,
) -> Vec<EvalSet> {
    split_sets(sequences, train_only_scenarios, Split::ALL_TESTS, radii)
}

/// Builds one set per forward query sequence that `split` selects, "All"
/// over them, and (when the split has reversed traversals)
/// [`REVERSE_SET`] over those. A scenario's database is its earliest traversal, whatever
/// the split; a scenario contributes to "All" when it has a selected
/// query sequence, or (for the test split) when it has no later
/// traversal at all and is not train-only (a database of distractors).
pub fn split_sets(
    sequences: &[SequencePoses<'_>],
    train_only_scenarios: &[u32],
    split: Split<'_>,
    radii: Radii,
) -> Vec<EvalSet> {
    let infos: Vec<&SequenceInfo> = sequences.iter().map(|s| s.info).collect();
    let database_of = |scenario: u32| database_of(&infos, scenario);
    let selected =
        |i: usize, db: usize| i != db && split.queries(sequences[i].info, train_only_scenarios);
    let mut scenarios: Vec<u32> = sequences.iter().map(|s| s.info.scenario).collect();
    scenarios.sort_unstable();
    scenarios.dedup();
    scenarios.retain(|&scenario| {
        let Some(db) = database_of(scenario) else {
            return false;
        };
        let mut later = (0..sequences.len())
            .filter(|&i| i != db && sequences[i].info.scenario == scenario)
            .peekable();
        let lone = later.peek().is_none();
        let any = later.any(|i| selected(i, db));
        any || (lone
            && matches!(split, Split::Test { .. })
            && !train_only_scenarios.contains(&scenario))
    });
    let mut sets = Vec::new();
    let mut all_db = Vec::new();
    let mut all_db_scenario = Vec::new();
    let mut all_queries = Vec::new();
    let mut reverse_queries = Vec::new();
    for &scenario in &scenarios {
        let Some(db) = database_of(scenario) else {
            continue;
        };
        let database: Vec<FrameRef> = (0..sequences[db].poses.len())
            .map(|scan| FrameRef { sequence: db, scan })
            .collect();
        let scen = vec![scenario; database.len()];
        let index = position_index(sequences, &database);
        // One set per forward query sequence, as the paper's tables
        // report them, each also in "All"; a reversed one only in the
        // reverse pool.
        for q in (0..sequences.len())
            .filter(|&i| sequences[i].info.scenario == scenario && selected(i, db))
        {
            let frames: Vec<FrameRef> = (0..sequences[q].poses.len())
                .map(|scan| FrameRef { sequence: q, scan })
                .collect();
            if split.reversed(sequences[q].info) {
                reverse_queries.extend(frames);
                continue;
            }
            sets.push(build_set(
                sequences[q].info.name.clone(),
                sequences,
                (database.clone(), scen.clone(), &index),
                &frames,
                radii,
            ));
            all_queries.extend(frames);
        }
        all_db.extend(database);
        all_db_scenario.extend(scen);
    }
    let all_index = position_index(sequences, &all_db);
    let reverse = (!reverse_queries.is_empty()).then(|| {
        build_set(
            REVERSE_SET.into(),
            sequences,
            (all_db.clone(), all_db_scenario.clone(), &all_index),
            &reverse_queries,
            radii,
        )
    });
    sets.push(build_set(
        ALL_SET.into(),
        sequences,
        (all_db, all_db_scenario, &all_index),
        &all_queries,
        radii,
    ));
    sets.extend(reverse);
    sets
}

/// The protocol's database of `scenario`: its earliest traversal (the
/// first listed among equals), as an index into `infos`.
pub(crate) fn database_of(infos: &[&SequenceInfo], scenario: u32) -> Option<usize> {
    (0..infos.len())
        .filter(|&i| infos[i].scenario == scenario)
        .min_by_key(|&i| (infos[i].traversal, i))
}

fn pose_of<'a>(sequences: &'a [SequencePoses<'_>], f: FrameRef) -> &'a Pose {
    &sequences[f.sequence].poses[f.scan]
}

/// A kiddo tree over the ground positions of `database`.
fn position_index(sequences: &[SequencePoses<'_>], database: &[FrameRef]) -> PositionIndex {
    let positions: Vec<[f64; 2]> = database
        .iter()
        .map(|&f| {
            let p = pose_of(sequences, f).position;
            [p[0], p[1]]
        })
        .collect();
    PositionIndex::new(&positions)
}

/// One set: its database (frames, their scenarios, and a tree over them,
/// built once per database) and queries.
fn build_set(
    name: String,
    sequences: &[SequencePoses<'_>],
    (database, database_scenario, index): (Vec<FrameRef>, Vec<u32>, &PositionIndex),
    queries: &[FrameRef],
    radii: Radii,
) -> EvalSet {
    let mut out = Vec::new();
    let mut left_out = 0;
    for &q in queries {
        let pose = pose_of(sequences, q);
        let scenario = sequences[q.sequence].info.scenario;
        let positives: Vec<usize> = index
            .within([pose.position[0], pose.position[1]], radii.positive_m)
            .into_iter()
            .filter(|&d| database_scenario[d] == scenario)
            .collect();
        let Some(&nearest) = positives.first() else {
            left_out += 1;
            continue;
        };
        let dyaw = crate::pose::heading_difference(
            pose.yaw(),
            pose_of(sequences, database[nearest]).yaw(),
        );
        out.push(Query {
            frame: q,
            scenario,
            positives,
            same_direction: dyaw < std::f64::consts::FRAC_PI_2,
        });
    }
    EvalSet {
        name,
        database,
        database_scenario,
        queries: out,
        left_out,
    }
}
