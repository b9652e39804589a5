//! The evaluation protocol (DESIGN.md, after AutoPlace and TransLoc4D): for
//! each scenario the earliest traversal is the database and the later ones
//! are queries, one set per query sequence (`1-2`, `3-3`, ... as in the
//! paper's tables); a query's positives are the database frames of its
//! scenario within a radius (5 m); queries with none are left out and
//! counted. "All" mixes every scenario's database and every query.

use crate::manifest::SequenceInfo;
use crate::places::PositionIndex;
use crate::pose::Pose;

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
    /// What this set is: the query sequence's name, or "All".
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

/// Builds one set per query sequence and "All". Sequences of
/// `train_only_scenarios` are skipped.
pub fn evaluation_sets(
    sequences: &[SequencePoses<'_>],
    train_only_scenarios: &[u32],
    radii: Radii,
) -> Vec<EvalSet> {
    let mut scenarios: Vec<u32> = sequences
        .iter()
        .map(|s| s.info.scenario)
        .filter(|s| !train_only_scenarios.contains(s))
        .collect();
    scenarios.sort_unstable();
    scenarios.dedup();
    let database_of = |scenario: u32| -> Option<usize> {
        (0..sequences.len())
            .filter(|&i| sequences[i].info.scenario == scenario)
            .min_by_key(|&i| (sequences[i].info.traversal, i))
    };
    let mut sets = Vec::new();
    let mut all_db = Vec::new();
    let mut all_db_scenario = Vec::new();
    let mut all_queries = Vec::new();
    for &scenario in &scenarios {
        let Some(db) = database_of(scenario) else {
            continue;
        };
        let database: Vec<FrameRef> = (0..sequences[db].poses.len())
            .map(|scan| FrameRef { sequence: db, scan })
            .collect();
        let queries: Vec<FrameRef> = (0..sequences.len())
            .filter(|&i| i != db && sequences[i].info.scenario == scenario)
            .flat_map(|i| {
                (0..sequences[i].poses.len()).map(move |scan| FrameRef { sequence: i, scan })
            })
            .collect();
        let scen = vec![scenario; database.len()];
        let index = position_index(sequences, &database);
        // One set per query sequence, as the paper's tables report them.
        for q in (0..sequences.len()).filter(|&i| i != db && sequences[i].info.scenario == scenario)
        {
            let frames: Vec<FrameRef> = queries
                .iter()
                .copied()
                .filter(|f| f.sequence == q)
                .collect();
            sets.push(build_set(
                sequences[q].info.name.clone(),
                sequences,
                (database.clone(), scen.clone(), &index),
                &frames,
                radii,
            ));
        }
        all_db.extend(database);
        all_db_scenario.extend(scen);
        all_queries.extend(queries);
    }
    let all_index = position_index(sequences, &all_db);
    sets.push(build_set(
        "All".into(),
        sequences,
        (all_db, all_db_scenario, &all_index),
        &all_queries,
        radii,
    ));
    sets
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
