//! Evaluation (paper Sec. IV-C): Recall@N, and precision/recall over a
//! descriptor-distance threshold with its maximum F1.

/// One evaluated query: its retrieved list and its true matches.
#[derive(Debug, Clone, PartialEq)]
pub struct QueryResult {
    /// Retrieved database indices with squared distances (or any score
    /// where lower is better), best first. A top-1 whose distance is not
    /// finite is no claim: a verifier rejected it, so it counts for
    /// Recall@N but never as an accepted match on the PR curve.
    pub retrieved: Vec<(usize, f32)>,
    /// Database indices that are true matches (e.g. within 5 m).
    pub positives: Vec<usize>,
    /// Whether the query faces the same way as its nearest true match.
    pub same_direction: bool,
}

/// Recall@N for N = 1..=`max_n`, and the PR curve.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Evaluation {
    /// Queries evaluated (with at least one positive).
    pub queries: usize,
    /// Queries left out by the caller (no positive), carried for the report.
    pub left_out: usize,
    /// `recall[n - 1]` is Recall@n in percent.
    pub recall: Vec<f64>,
    /// Recall@N of the same-direction queries, and how many there are.
    pub recall_same: (Vec<f64>, usize),
    /// Recall@N of the opposite-direction queries, and how many there are.
    pub recall_opposite: (Vec<f64>, usize),
    /// (threshold, precision, recall) over the top-1 distance.
    pub pr_curve: Vec<(f32, f64, f64)>,
    /// The best F1 on the curve.
    pub max_f1: f64,
    /// The largest recall (percent) on the curve at 100 % precision: the
    /// queries accepted before the first wrong top-1 (loop closure's
    /// operating point in SLAM, where one false closure breaks the map).
    pub recall_at_full_precision: f64,
}

fn recall_at(results: &[&QueryResult], max_n: usize) -> Vec<f64> {
    let mut hits = vec![0usize; max_n];
    for r in results {
        if let Some(first) = r
            .retrieved
            .iter()
            .take(max_n)
            .position(|(i, _)| r.positives.contains(i))
        {
            for h in &mut hits[first..] {
                *h += 1;
            }
        }
    }
    hits.iter()
        .map(|&h| {
            if results.is_empty() {
                0.0
            } else {
                100.0 * h as f64 / results.len() as f64
            }
        })
        .collect()
}

/// Evaluates `results` (queries without positives already left out and
/// counted in `left_out`).
pub fn evaluate(results: &[QueryResult], left_out: usize, max_n: usize) -> Evaluation {
    let all: Vec<&QueryResult> = results.iter().collect();
    let same: Vec<&QueryResult> = results.iter().filter(|r| r.same_direction).collect();
    let opposite: Vec<&QueryResult> = results.iter().filter(|r| !r.same_direction).collect();
    // PR over the top-1 distance: a query is "accepted" below the threshold;
    // precision is the share of accepted top-1 matches that are correct,
    // recall the share of all queries accepted and correct. A non-finite
    // top-1 is never accepted.
    let mut top1: Vec<(f32, bool)> = results
        .iter()
        .filter_map(|r| {
            r.retrieved
                .first()
                .filter(|(_, d)| d.is_finite())
                .map(|&(i, d)| (d, r.positives.contains(&i)))
        })
        .collect();
    top1.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut pr_curve = Vec::with_capacity(top1.len());
    let mut correct = 0usize;
    let mut max_f1: f64 = 0.0;
    let mut recall_at_full_precision: f64 = 0.0;
    for (k, &(d, ok)) in top1.iter().enumerate() {
        correct += usize::from(ok);
        // Emit a point after the last of equal distances only.
        if top1.get(k + 1).is_some_and(|n| n.0 == d) {
            continue;
        }
        let precision = correct as f64 / (k + 1) as f64;
        let recall = if results.is_empty() {
            0.0
        } else {
            correct as f64 / results.len() as f64
        };
        if precision + recall > 0.0 {
            max_f1 = max_f1.max(2.0 * precision * recall / (precision + recall));
        }
        if precision >= 1.0 {
            recall_at_full_precision = recall_at_full_precision.max(100.0 * recall);
        }
        pr_curve.push((d, precision, recall));
    }
    Evaluation {
        queries: results.len(),
        left_out,
        recall: recall_at(&all, max_n),
        recall_same: (recall_at(&same, max_n), same.len()),
        recall_opposite: (recall_at(&opposite, max_n), opposite.len()),
        pr_curve,
        max_f1,
        recall_at_full_precision,
    }
}

/// One evaluated set (a sequence's database and queries, or "All").
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct SetReport {
    /// The set's name.
    pub name: String,
    /// Its evaluation.
    pub evaluation: Evaluation,
}

/// A report of one method over every set, in markdown and JSON.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Report {
    /// What was evaluated (method, dataset).
    pub title: String,
    /// Radius of a true match (m).
    pub positive_radius_m: f64,
    /// The sets.
    pub sets: Vec<SetReport>,
}

fn at(v: &[f64], n: usize) -> String {
    v.get(n - 1)
        .map_or_else(|| "-".into(), |x| format!("{x:.1}"))
}

impl Report {
    /// Markdown: the protocol in words, then one row per set with
    /// Recall@1/5/10 in total and split by direction, max F1 and the
    /// recall at 100 % precision.
    pub fn to_markdown(&self) -> String {
        let r = self.positive_radius_m;
        let mut s = format!(
            "## {}\n\nProtocol: for each scenario the earliest traversal is the database and later traversals \
             are queries; a query is correct at N when any of its top-N database entries lies within {r} m of it; \
             queries with no database entry within {r} m are left out and counted. \"All\" mixes every \
             scenario's database and pools the forward query sets; \"reverse\", where there is one, pools the \
             reversed traversals against the same database and is never in \"All\". Same/opposite: whether \
             the query faces the way of its nearest true match.\n\n",
            self.title
        );
        s.push_str("| set | queries | left out | R@1 | R@5 | R@10 | same: n, R@1, R@5, R@10 | opposite: n, R@1, R@5, R@10 | max F1 | R at 100 % P |\n");
        s.push_str("|---|---|---|---|---|---|---|---|---|---|\n");
        for set in &self.sets {
            let e = &set.evaluation;
            let (same, ns) = (&e.recall_same.0, e.recall_same.1);
            let (opp, no) = (&e.recall_opposite.0, e.recall_opposite.1);
            s.push_str(&format!(
                "| {} | {} | {} | {} | {} | {} | {ns}, {}, {}, {} | {no}, {}, {}, {} | {:.3} | {:.1} |\n",
                set.name,
                e.queries,
                e.left_out,
                at(&e.recall, 1),
                at(&e.recall, 5),
                at(&e.recall, 10),
                at(same, 1),
                at(same, 5),
                at(same, 10),
                at(opp, 1),
                at(opp, 5),
                at(opp, 10),
                e.max_f1,
                e.recall_at_full_precision
            ));
        }
        s
    }

    /// The whole report, curves included, as JSON.
    pub fn to_json(&self) -> String {
        // Serialising plain numbers and strings cannot fail; NaN would be
        // written as null by serde_json's policy, never an error.
        serde_json::to_string_pretty(self).unwrap_or_else(|e| format!("{{\"error\": \"{e}\"}}"))
    }
}
