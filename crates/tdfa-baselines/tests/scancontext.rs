//! ScanContext end to end on a `tiny` simulated dataset: Recall@1/5/10 by
//! the same protocol and evaluation code as the model. Another preset runs
//! with `TDFA_PRESET=demo cargo test --release -p tdfa-baselines -- --nocapture`
//! (its numbers are printed; the assertions are tiny's).

use tdfa_baselines::{ScanContextConfig, ScanContextDatabase};
use tdfa_data::{Pose, Radii, SequenceInfo, SequencePoses, Split, split_sets};
use tdfa_radar::{EgoVelocityEstimator, remove_dynamic_points, scan_rng};
use tdfa_retrieval::{QueryResult, Report, SetReport, evaluate};
use tdfa_sim::{SimConfig, simulate};

#[test]
fn scancontext_recall_on_the_tiny_world() {
    let preset = std::env::var("TDFA_PRESET").unwrap_or_else(|_| "tiny".into());
    let cfg = SimConfig::preset(&preset).expect("a preset: tiny, demo or paper");
    let seqs = simulate(&cfg).expect("simulate");
    let est = EgoVelocityEstimator::new(Default::default()).expect("estimator");
    // Static points only, as TDFANet's DPR gives the model.
    let statics: Vec<Vec<tdfa_radar::RadarScan>> = seqs
        .iter()
        .map(|s| {
            s.scans
                .iter()
                .enumerate()
                .map(
                    |(i, scan)| match remove_dynamic_points(scan, &est, &mut scan_rng(3, i)) {
                        Ok(d) => d.static_scan,
                        Err(_) => scan.clone(),
                    },
                )
                .collect()
        })
        .collect();
    let infos: Vec<SequenceInfo> = seqs
        .iter()
        .map(|s| SequenceInfo {
            name: s.name.clone(),
            scenario: s.scenario,
            traversal: s.traversal,
            scans: s.scans.len(),
            ego_velocity: true,
            labels: true,
        })
        .collect();
    let poses: Vec<Vec<Pose>> = seqs
        .iter()
        .map(|s| {
            s.poses
                .iter()
                .map(|p| Pose::planar(p.timestamp_secs, p.x, p.y, 0.0, p.yaw))
                .collect()
        })
        .collect();
    let views: Vec<SequencePoses<'_>> = infos
        .iter()
        .zip(&poses)
        .map(|(info, p)| SequencePoses { info, poses: p })
        .collect();
    let train_only: Vec<u32> = cfg
        .scenarios
        .iter()
        .filter(|s| s.train_only)
        .map(|s| s.scenario)
        .collect();
    // The preset's test split: its validation town left out, its
    // reversed traversals pooled apart.
    let reverse = cfg.reverse();
    let split = Split::Test {
        validation: &cfg.validation,
        reverse: &reverse,
    };
    let sets = split_sets(&views, &train_only, split, Radii::default());
    let mut report = Report {
        title: format!("ScanContext on the `{preset}` world"),
        positive_radius_m: Radii::default().positive_m,
        sets: Vec::new(),
    };
    for set in &sets {
        let db_scans: Vec<_> = set
            .database
            .iter()
            .map(|f| statics[f.sequence][f.scan].clone())
            .collect();
        let db =
            ScanContextDatabase::new(&db_scans, ScanContextConfig::default()).expect("database");
        let results: Vec<QueryResult> = set
            .queries
            .iter()
            .map(|q| QueryResult {
                retrieved: db
                    .query(&statics[q.frame.sequence][q.frame.scan], 25)
                    .expect("query"),
                positives: q.positives.clone(),
                same_direction: q.same_direction,
            })
            .collect();
        let e = evaluate(&results, set.left_out, 25);
        eprintln!(
            "ScanContext on {preset}, set {}: {} queries ({} left out): Recall@1 {:.1}, @5 {:.1}, @10 {:.1}; same direction ({}) R@1 {:.1}, opposite ({}) R@1 {:.1}; max F1 {:.3}",
            set.name,
            e.queries,
            e.left_out,
            e.recall[0],
            e.recall[4],
            e.recall[9],
            e.recall_same.1,
            e.recall_same.0[0],
            e.recall_opposite.1,
            e.recall_opposite.0[0],
            e.max_f1
        );
        report.sets.push(SetReport {
            name: set.name.clone(),
            evaluation: e,
        });
    }
    if let Some(dir) = std::env::var_os("TDFA_REPORT_DIR") {
        let dir = std::path::PathBuf::from(dir);
        std::fs::create_dir_all(&dir).expect("report dir");
        std::fs::write(
            dir.join(format!("scancontext-{preset}.md")),
            report.to_markdown(),
        )
        .expect("write md");
        std::fs::write(
            dir.join(format!("scancontext-{preset}.json")),
            report.to_json(),
        )
        .expect("write json");
        report
            .write_png(&dir.join(format!("scancontext-{preset}.png")), 1100, 420)
            .expect("write png");
    }
    assert!(
        report
            .to_markdown()
            .contains(&format!("| {} |", sets[0].name))
    );
    let e = report.sets[0].evaluation.clone();
    if preset != "tiny" {
        return;
    }
    assert!(e.queries > 100);
    // Better than chance by far: a random pick from the ~150 database frames
    // would hit a 5 m neighbourhood (about 10 frames) 7 % of the time.
    assert!(e.recall[0] > 20.0, "{}", e.recall[0]);
    assert!(e.recall[9] >= e.recall[0]);
}
