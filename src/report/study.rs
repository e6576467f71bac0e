//! The study's comparison of recipes (`ljepa study compare`, docs/protocol.md §3.6): one
//! action-sensitivity report (`ljepa report`) scores the start and every fine-tuned run on the
//! same test trajectories; this groups the runs by recipe (one run per seed) and puts every number
//! of Table 1 and every difference between recipes on the two-level paired bootstrap of
//! [`paired_bootstrap`] (seeds, then the shared trajectories), at every horizon.
//!
//! Nothing is rolled out again: the per-trajectory values of `report.json` are the input, so the
//! comparison can be redrawn (other pairs, other resamples) without the predictors.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde_json::{json, Value};

use super::action_sensitivity::CONDITIONS;
use super::plot::{line_plot_png, line_plot_png_with_refs, RefLine, Series};
use super::stats::{
    estimate_of, interval_text, paired_bootstrap, Estimate, PairedDifference, SeedPairing,
};
use crate::error::{bail, ensure, Context, Result};
use crate::formats::{REPORT_ACTION_SENSITIVITY, REPORT_HORIZON_SWEEP, REPORT_STUDY_COMPARE};
use crate::io::{read_report_json, sha256_file, write_bytes_atomic, write_json_atomic};

/// One recipe: its name and the report's checkpoint names of its runs, one per seed.
#[derive(Debug, Clone, PartialEq)]
pub struct Recipe {
    /// The recipe's name in the tables and figures (e.g. `v6b`).
    pub name: String,
    /// The checkpoints' names in `report.json` (`checkpoints[].name`), one per seed.
    pub runs: Vec<String>,
}

/// The inputs and settings of `ljepa study compare`.
#[derive(Debug, Clone)]
pub struct CompareOptions {
    /// The action-sensitivity report (`report.json`) that scored every run.
    pub report: PathBuf,
    /// The recipes, in table order; the start (a recipe of one run) among them.
    pub recipes: Vec<Recipe>,
    /// Pairs (a, b) of recipe names: Δ(a) − Δ(b) at every horizon.
    pub comparisons: Vec<(String, String)>,
    /// The horizon sweep (`ljepa sweep`'s sweep.json) over the same checkpoints, for
    /// Figure 3 across recipes: accuracy per recipe and fraction, paired against the head on
    /// ground-truth slots over the same trajectories.
    pub sweep: Option<PathBuf>,
    /// Bootstrap resamples of every interval.
    pub resamples: usize,
    /// Seed of the resampling streams (each number has its own stream derived from it).
    pub seed: u64,
    /// Output folder: `study.json`, `study.md`, `figure1_delta_vs_horizon.png` (and with a sweep
    /// `figure3_task_match.png`).
    pub out: Option<PathBuf>,
}

/// What `compare` returns (and, with `out`, writes).
pub struct CompareOutput {
    /// `study.json`: settings, the report's hash, every estimate and difference.
    pub json: Value,
    /// `study.md`: Table 1 across recipes and the paired differences.
    pub markdown: String,
}

/// A recipe's per-seed, per-trajectory values of one quantity at one horizon.
type Runs = Vec<Vec<f64>>;

/// The quantities of Table 1, each a function of one run's per-trajectory values.
const QUANTITIES: [&str; 9] = [
    "gt",
    "zero",
    "random",
    "shuffled",
    "delta_zero",
    "delta_random",
    "delta_shuffled",
    "persistence",
    "gt_minus_persistence",
];

/// The quantities each `--compare` pair is differenced on: Δ = GT − Zero, and GT cos@k.
const PAIR_QUANTITIES: [&str; 2] = ["delta_zero", "gt"];

/// The report's per-trajectory numbers, read and checked.
struct ReportValues {
    horizons: Vec<usize>,
    trajectories: usize,
    /// checkpoint → condition → horizon → per trajectory
    checkpoints: BTreeMap<String, BTreeMap<String, BTreeMap<usize, Vec<f64>>>>,
    persistence: BTreeMap<usize, Vec<f64>>,
}

fn read_report(path: &Path) -> Result<(Value, ReportValues)> {
    let p = path.display();
    let json = read_report_json(
        path,
        REPORT_ACTION_SENSITIVITY,
        "an action-sensitivity report",
        "ljepa report",
    )?;
    let horizons: Vec<usize> = serde_json::from_value(json["config"]["horizons"].clone())
        .with_context(|| format!("{p}: config.horizons is missing or not a list of integers"))?;
    ensure!(!horizons.is_empty(), "{p}: config.horizons is empty");
    let per = &json["per_trajectory"];
    let parse = |v: &Value, what: &str| -> Result<BTreeMap<usize, Vec<f64>>> {
        let by_k: BTreeMap<String, Vec<Option<f64>>> = serde_json::from_value(v.clone())
            .with_context(|| format!("{p}: per_trajectory.{what} is missing or malformed"))?;
        let mut out = BTreeMap::new();
        for (k, vals) in by_k {
            let kk: usize = k
                .parse()
                .with_context(|| format!("{p}: per_trajectory.{what}: horizon {k:?}"))?;
            let vals: Vec<f64> = vals
                .into_iter()
                .enumerate()
                .map(|(i, v)| {
                    v.filter(|x| x.is_finite()).with_context(|| {
                        format!("{p}: per_trajectory.{what}, horizon {k}, trajectory {i} is not a finite number")
                    })
                })
                .collect::<Result<_>>()?;
            out.insert(kk, vals);
        }
        Ok(out)
    };
    let persistence = parse(&per["persistence"], "persistence")?;
    let ck_map = per["checkpoints"]
        .as_object()
        .with_context(|| format!("{p}: per_trajectory.checkpoints is missing"))?;
    let mut checkpoints = BTreeMap::new();
    for (name, conds) in ck_map {
        let mut by_cond = BTreeMap::new();
        for c in CONDITIONS {
            by_cond.insert(
                c.to_string(),
                parse(&conds[c], &format!("checkpoints.{name}.{c}"))?,
            );
        }
        checkpoints.insert(name.clone(), by_cond);
    }
    let trajectories = persistence.values().next().map_or(0, |v| v.len());
    ensure!(trajectories > 0, "{p}: no trajectories");
    for &k in &horizons {
        let n = persistence.get(&k).map(|v| v.len());
        ensure!(
            n == Some(trajectories),
            "{p}: per_trajectory.persistence has no {trajectories} values at horizon {k}"
        );
        for (name, conds) in &checkpoints {
            for (c, by_k) in conds {
                ensure!(
                    by_k.get(&k).map(|v| v.len()) == Some(trajectories),
                    "{p}: per_trajectory.checkpoints.{name}.{c} has no {trajectories} values at horizon {k}"
                );
            }
        }
    }
    Ok((
        json,
        ReportValues {
            horizons,
            trajectories,
            checkpoints,
            persistence,
        },
    ))
}

impl ReportValues {
    /// One run's per-trajectory values of `quantity` at horizon `k`.
    fn quantity(&self, run: &str, quantity: &str, k: usize) -> Vec<f64> {
        let c = &self.checkpoints[run];
        let v = |cond: &str| &c[cond][&k];
        let pers = &self.persistence[&k];
        let diff = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| x - y).collect();
        match quantity {
            "gt" | "zero" | "random" | "shuffled" => v(quantity).clone(),
            "delta_zero" => diff(v("gt"), v("zero")),
            "delta_random" => diff(v("gt"), v("random")),
            "delta_shuffled" => diff(v("gt"), v("shuffled")),
            "persistence" => pers.clone(),
            "gt_minus_persistence" => diff(v("gt"), pers),
            _ => unreachable!("not a quantity of Table 1: {quantity}"),
        }
    }

    fn runs(&self, recipe: &Recipe, quantity: &str, k: usize) -> Runs {
        recipe
            .runs
            .iter()
            .map(|r| self.quantity(r, quantity, k))
            .collect()
    }
}

/// The sweep's per-trajectory correctness: 1 where the head's arg-max logit is the answer (a tie
/// with a distractor counts as wrong, as the sweep scores it), else 0.
struct SweepValues {
    /// Observed fractions f, as the sweep lists them.
    fractions: Vec<f64>,
    /// Their keys in sweep.json (the shortest decimal).
    keys: Vec<String>,
    chance: f64,
    /// The head on ground-truth slots.
    ground_truth: Vec<f64>,
    /// checkpoint → fraction key → per trajectory
    checkpoints: BTreeMap<String, BTreeMap<String, Vec<f64>>>,
}

impl SweepValues {
    /// A recipe's per-seed, per-trajectory correctness at fraction key `k`.
    fn runs(&self, recipe: &Recipe, k: &str) -> Runs {
        recipe
            .runs
            .iter()
            .map(|r| self.checkpoints[r][k].clone())
            .collect()
    }
}

fn correctness(logits: &Value, answers: &[usize], what: &str, p: &str) -> Result<Vec<f64>> {
    let rows = logits
        .as_array()
        .with_context(|| format!("{p}: logits.{what} is missing"))?;
    ensure!(
        rows.len() == answers.len(),
        "{p}: logits.{what} has {} trajectories, the sweep {}",
        rows.len(),
        answers.len()
    );
    rows.iter()
        .zip(answers)
        .enumerate()
        .map(|(i, (row, &ans))| {
            let l: Vec<f64> = serde_json::from_value(row.clone()).with_context(|| {
                format!("{p}: logits.{what}, trajectory {i} is not a list of numbers")
            })?;
            ensure!(
                ans < l.len() && l.iter().all(|x| x.is_finite()),
                "{p}: logits.{what}, trajectory {i}: {} logits for answer {ans}, or one not finite",
                l.len()
            );
            let right = l.iter().enumerate().all(|(j, &x)| j == ans || x < l[ans]);
            Ok(if right { 1.0 } else { 0.0 })
        })
        .collect()
}

fn read_sweep(path: &Path) -> Result<(Value, SweepValues)> {
    let p = path.display().to_string();
    let json = read_report_json(path, REPORT_HORIZON_SWEEP, "a horizon sweep", "ljepa sweep")?;
    let fractions: Vec<f64> = serde_json::from_value(json["config"]["fractions"].clone())
        .with_context(|| format!("{p}: config.fractions is missing"))?;
    let answers: Vec<usize> = json["trajectories"]
        .as_array()
        .with_context(|| format!("{p}: trajectories is missing"))?
        .iter()
        .enumerate()
        .map(|(i, t)| {
            t["answer"]
                .as_u64()
                .map(|a| a as usize)
                .with_context(|| format!("{p}: trajectories[{i}].answer is missing"))
        })
        .collect::<Result<_>>()?;
    ensure!(!answers.is_empty(), "{p}: no trajectories");
    // the keys as the sweep wrote them: each trajectory's `observed` map is keyed the same way
    let keys: Vec<String> = fractions
        .iter()
        .map(|f| {
            let k = format!("{f}");
            ensure!(
                json["trajectories"][0]["observed"].get(&k).is_some(),
                "{p}: fraction {f} has no entry in trajectories[0].observed"
            );
            Ok(k)
        })
        .collect::<Result<_>>()?;
    let ground_truth = correctness(
        &json["logits"]["ground_truth"],
        &answers,
        "ground_truth",
        &p,
    )?;
    let mut checkpoints = BTreeMap::new();
    let cks = json["logits"]["checkpoints"]
        .as_object()
        .with_context(|| format!("{p}: logits.checkpoints is missing"))?;
    for (name, by_f) in cks {
        let mut m = BTreeMap::new();
        for k in &keys {
            m.insert(
                k.clone(),
                correctness(&by_f[k], &answers, &format!("checkpoints.{name}.{k}"), &p)?,
            );
        }
        checkpoints.insert(name.clone(), m);
    }
    let chance = json["config"]["chance"].as_f64().unwrap_or(f64::NAN);
    Ok((
        json,
        SweepValues {
            fractions,
            keys,
            chance,
            ground_truth,
            checkpoints,
        },
    ))
}

/// Figure 3 across recipes: per recipe and fraction, the accuracy over its seeds and the
/// trajectories, and its difference from the ground-truth-slot accuracy on the same
/// trajectories, both with the two-level interval.
fn sweep_table(opts: &CompareOptions, sw: &SweepValues, p: &str) -> Result<Vec<Value>> {
    let mut rows = vec![];
    let gt = vec![sw.ground_truth.clone()];
    for (gi, rec) in opts.recipes.iter().enumerate() {
        for run in &rec.runs {
            ensure!(
                sw.checkpoints.contains_key(run),
                "--recipe {}: the sweep {p} has no checkpoint named {run:?} (it has {:?})",
                rec.name,
                sw.checkpoints.keys().collect::<Vec<_>>()
            );
        }
        for (fi, (f, k)) in sw.fractions.iter().zip(&sw.keys).enumerate() {
            let runs = sw.runs(rec, k);
            // tags past the action-sensitivity report's: quantity index QUANTITIES.len() + 1, + 2
            let q = QUANTITIES.len();
            let acc = two_level_mean(&runs, opts.resamples, stream_seed(opts.seed, gi, q + 1, fi))?;
            let vs_gt = paired_bootstrap(
                &runs,
                &gt,
                SeedPairing::Independent,
                opts.resamples,
                stream_seed(opts.seed, gi, q + 2, fi),
            )?;
            rows.push(
                json!({"recipe": rec.name, "fraction": f, "predicted_percent": 100.0 * (1.0 - f),
                             "seeds": rec.runs.len(), "accuracy": acc, "minus_ground_truth": vs_gt,
                             "supports": supports(&vs_gt)}),
            );
        }
    }
    Ok(rows)
}

/// Figure 3's pairs: per `--compare` pair and fraction, accuracy(a) − accuracy(b) on the same
/// trajectories, the two recipes' seeds resampled independently.
fn sweep_differences(opts: &CompareOptions, sw: &SweepValues) -> Result<Vec<Value>> {
    let mut diffs = vec![];
    let runs = |name: &str, k: &str| -> Runs {
        let rec = opts
            .recipes
            .iter()
            .find(|r| r.name == name)
            .expect("checked");
        sw.runs(rec, k)
    };
    for (pi, (a, b)) in opts.comparisons.iter().enumerate() {
        for (fi, (f, k)) in sw.fractions.iter().zip(&sw.keys).enumerate() {
            let d = paired_bootstrap(
                &runs(a, k),
                &runs(b, k),
                SeedPairing::Independent,
                opts.resamples,
                stream_seed(opts.seed, opts.recipes.len() + pi, QUANTITIES.len() + 8, fi),
            )
            .with_context(|| format!("--compare {a}:{b}, task match at fraction {f}"))?;
            diffs.push(
                json!({"a": a, "b": b, "fraction": f, "predicted_percent": 100.0 * (1.0 - f),
                              "quantity": "accuracy", "difference": d, "supports": supports(&d)}),
            );
        }
    }
    Ok(diffs)
}

/// The mean of a recipe's runs with the two-level interval (seeds, then trajectories).
pub(crate) fn two_level_mean(runs: &Runs, resamples: usize, seed: u64) -> Result<PairedDifference> {
    let zeros = vec![vec![0.0; runs[0].len()]];
    paired_bootstrap(runs, &zeros, SeedPairing::Independent, resamples, seed)
}

/// A distinct resampling seed per number: the options' seed, the recipe or pair, the quantity
/// and the horizon (so that no two intervals share a stream, and each is reproducible alone).
fn stream_seed(seed: u64, group: usize, quantity: usize, horizon: usize) -> u64 {
    seed.wrapping_mul(1_000_003)
        .wrapping_add((group as u64) << 24 | (quantity as u64) << 12 | horizon as u64)
}

fn check_options(opts: &CompareOptions, r: &ReportValues) -> Result<()> {
    let p = opts.report.display();
    ensure!(!opts.recipes.is_empty(), "--recipe: give at least one");
    ensure!(opts.resamples >= 1, "--resamples must be at least 1");
    let mut seen_runs: Vec<&str> = vec![];
    for (i, rec) in opts.recipes.iter().enumerate() {
        ensure!(
            !rec.name.is_empty() && !rec.runs.is_empty(),
            "--recipe {}: needs NAME=RUN[,RUN...]",
            rec.name
        );
        ensure!(
            !opts.recipes[..i].iter().any(|o| o.name == rec.name),
            "--recipe {}: named twice",
            rec.name
        );
        for run in &rec.runs {
            if !r.checkpoints.contains_key(run) {
                let known: Vec<&String> = r.checkpoints.keys().collect();
                bail!(
                    "--recipe {}: {p} has no checkpoint named {run:?} (it has {known:?})",
                    rec.name
                );
            }
            ensure!(
                !seen_runs.contains(&run.as_str()),
                "--recipe {}: run {run:?} is given twice (each run is one seed of one recipe)",
                rec.name
            );
            seen_runs.push(run);
        }
    }
    for (a, b) in &opts.comparisons {
        for n in [a, b] {
            ensure!(
                opts.recipes.iter().any(|r| &r.name == n),
                "--compare {a}:{b}: no recipe named {n:?}"
            );
        }
        ensure!(a != b, "--compare {a}:{b}: a recipe against itself");
    }
    Ok(())
}

/// Runs the comparison: reads the report, computes every estimate and difference, writes the
/// outputs when `out` is set.
pub fn compare(opts: &CompareOptions) -> Result<CompareOutput> {
    let (report, r) = read_report(&opts.report)?;
    check_options(opts, &r)?;
    let report_sha = sha256_file(&opts.report)?;
    let mut table = vec![];
    for (gi, rec) in opts.recipes.iter().enumerate() {
        for (hi, &k) in r.horizons.iter().enumerate() {
            let mut est = serde_json::Map::new();
            for (qi, q) in QUANTITIES.iter().enumerate() {
                let runs = r.runs(rec, q, k);
                let e = two_level_mean(&runs, opts.resamples, stream_seed(opts.seed, gi, qi, hi))
                    .with_context(|| format!("recipe {}, {q} at horizon {k}", rec.name))?;
                est.insert(q.to_string(), json!(e));
            }
            let per_seed: Vec<f64> = rec
                .runs
                .iter()
                .map(|run| super::stats::mean(&r.quantity(run, "delta_zero", k)))
                .collect();
            table.push(
                json!({"recipe": rec.name, "horizon": k, "seeds": rec.runs.len(),
                              "estimates": est, "delta_zero_per_seed": per_seed}),
            );
        }
    }
    let sweep = match &opts.sweep {
        None => None,
        Some(path) => {
            let (sj, sw) = read_sweep(path)?;
            let rows = sweep_table(opts, &sw, &path.display().to_string())?;
            let pairs = sweep_differences(opts, &sw)?;
            let gt = two_level_mean(
                &[sw.ground_truth.clone()].to_vec(),
                opts.resamples,
                stream_seed(opts.seed, 0, QUANTITIES.len() + 3, 0),
            )?;
            Some(json!({
                "file": path.display().to_string(), "sha256": sha256_file(path)?,
                "head": sj["inputs"]["head"]["file"], "head_sha256": sj["inputs"]["head"]["sha256"],
                "slots_manifest_sha256": sj["inputs"]["manifest_sha256"],
                "trajectories": sw.ground_truth.len(), "chance": sw.chance,
                "ground_truth": gt, "table": rows, "differences": pairs,
            }))
        }
    };
    let mut diffs = vec![];
    let offset = opts.recipes.len();
    for (pi, (a, b)) in opts.comparisons.iter().enumerate() {
        let ra = opts.recipes.iter().find(|x| &x.name == a).expect("checked");
        let rb = opts.recipes.iter().find(|x| &x.name == b).expect("checked");
        // Δ, the question; GT cos@k, what the action sensitivity costs (or buys) in accuracy
        for (di, quantity) in PAIR_QUANTITIES.iter().enumerate() {
            for (hi, &k) in r.horizons.iter().enumerate() {
                let d = paired_bootstrap(
                    &r.runs(ra, quantity, k),
                    &r.runs(rb, quantity, k),
                    // recipes are fine-tuned independently: seed i of one is not seed i of another
                    SeedPairing::Independent,
                    opts.resamples,
                    // (delta_zero kept its stream from before GT differences were added)
                    stream_seed(opts.seed, offset + pi, QUANTITIES.len() + 4 * di, hi),
                )
                .with_context(|| format!("--compare {a}:{b}, {quantity} at horizon {k}"))?;
                diffs.push(json!({"a": a, "b": b, "horizon": k, "quantity": quantity,
                                  "difference": d, "supports": supports(&d)}));
            }
        }
    }
    let json = json!({
        "report": REPORT_STUDY_COMPARE,
        "ljepa_version": env!("CARGO_PKG_VERSION"),
        "config": {
            "recipes": opts.recipes.iter().map(|r| json!({"name": r.name, "runs": r.runs})).collect::<Vec<_>>(),
            "comparisons": opts.comparisons.iter().map(|(a, b)| json!([a, b])).collect::<Vec<_>>(),
            "resamples": opts.resamples, "seed": opts.seed,
            "interval": "two-level percentile bootstrap: seeds (runs), then the shared trajectories (src/report/stats.rs paired_bootstrap); recipes' seeds independent",
        },
        "inputs": {
            "report": opts.report.display().to_string(), "report_sha256": report_sha,
            "slots_manifest_sha256": report["inputs"]["manifest_sha256"],
            "checkpoints": report["checkpoints"],
            "trajectories": r.trajectories,
        },
        "horizons": r.horizons,
        "table": table,
        "differences": diffs,
        "sweep": sweep,
    });
    let markdown = markdown(opts, &r, &json);
    if let Some(out) = &opts.out {
        write_outputs(out, &json, &markdown, &r.horizons)?;
    }
    Ok(CompareOutput { json, markdown })
}

/// What an interval supports: a sign where it excludes 0, otherwise nothing.
fn supports(d: &PairedDifference) -> &'static str {
    if d.lo > 0.0 {
        "a > b"
    } else if d.hi < 0.0 {
        "a < b"
    } else {
        "not resolved (the interval holds 0)"
    }
}

fn markdown(opts: &CompareOptions, r: &ReportValues, json: &Value) -> String {
    let mut md = String::from("# The study: Table 1 across recipes (docs/protocol.md §3.6)\n\n");
    md += &format!(
        "cos@k on {} test trajectories (the same for every run); each recipe's mean over its seeds and the trajectories, [95 % two-level bootstrap interval: seeds, then trajectories; {} resamples]. Δ = GT − Zero; Pers. = persistence (the last history frame repeated).\n\n",
        r.trajectories, opts.resamples
    );
    let rows = json["table"].as_array().cloned().unwrap_or_default();
    for &k in &r.horizons {
        md += &format!("## Horizon k = {k}\n\n| recipe | seeds | GT | Zero | Random | Shuffled | Δ | GT − Rand | GT − Pers. |\n|---|---|---|---|---|---|---|---|---|\n");
        for row in rows.iter().filter(|x| x["horizon"] == k) {
            let e = &row["estimates"];
            md += &format!(
                "| {} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
                row["recipe"].as_str().unwrap_or("?"),
                row["seeds"],
                interval_text(&e["gt"], 3, false),
                interval_text(&e["zero"], 3, false),
                interval_text(&e["random"], 3, false),
                interval_text(&e["shuffled"], 3, false),
                interval_text(&e["delta_zero"], 4, false),
                interval_text(&e["delta_random"], 4, false),
                interval_text(&e["gt_minus_persistence"], 4, false),
            );
        }
        if let Some(row) = rows.iter().find(|x| x["horizon"] == k) {
            md += &format!(
                "| persistence | – | {} | | | | | | |\n",
                interval_text(&row["estimates"]["persistence"], 3, false)
            );
        }
        md += "\n";
    }
    let diffs = json["differences"].as_array().cloned().unwrap_or_default();
    if !diffs.is_empty() {
        for (quantity, title) in [
            ("delta_zero", "Δ(a) − Δ(b), the action sensitivity"),
            ("gt", "GT(a) − GT(b), the accuracy under the true actions"),
        ] {
            md += &format!("## Paired differences between recipes: {title}\n\n| a | b |");
            for &k in &r.horizons {
                md += &format!(" k = {k} |");
            }
            md += "\n|---|---|";
            md += &"---|".repeat(r.horizons.len());
            md += "\n";
            for (a, b) in &opts.comparisons {
                md += &format!("| {a} | {b} |");
                for &k in &r.horizons {
                    let d = diffs.iter().find(|d| {
                        d["a"] == a.as_str()
                            && d["b"] == b.as_str()
                            && d["horizon"] == k
                            && d["quantity"] == quantity
                    });
                    md += &match d {
                        Some(d) => format!(
                            " {} {} |",
                            interval_text(&d["difference"], 4, false),
                            mark(d)
                        ),
                        None => " – |".into(),
                    };
                }
                md += "\n";
            }
            md += "\n";
        }
        md += "(+: the interval lies above 0, −: below, ·: it holds 0.)\n";
    }
    if let Some(sw) = json["sweep"].as_object() {
        md += &format!(
            "\n## Figure 3: task-match accuracy against the predicted share\n\nThe frozen head on {} test trajectories of its own family; the first f of each trajectory observed, the rest rolled out under the ground-truth actions. Accuracy (%) over each recipe's seeds and the trajectories, and its difference from the head on ground-truth slots over the same trajectories (two-level intervals). Ground-truth slots: {}; chance {:.1} %.\n\n| recipe | seeds |",
            sw["trajectories"],
            pct(&sw["ground_truth"]),
            100.0 * sw["chance"].as_f64().unwrap_or(f64::NAN)
        );
        let rows = sw["table"].as_array().cloned().unwrap_or_default();
        let mut fracs: Vec<f64> = vec![];
        for r in &rows {
            let f = r["fraction"].as_f64().unwrap_or(f64::NAN);
            if !fracs.contains(&f) {
                fracs.push(f);
            }
        }
        for f in &fracs {
            md += &format!(" {:.0} % predicted | − GT |", 100.0 * (1.0 - f));
        }
        md += "\n|---|---|";
        md += &"---|---|".repeat(fracs.len());
        md += "\n";
        for rec in &opts.recipes {
            md += &format!("| {} | {} |", rec.name, rec.runs.len());
            for f in &fracs {
                match rows.iter().find(|r| {
                    r["recipe"] == rec.name.as_str() && r["fraction"].as_f64() == Some(*f)
                }) {
                    Some(r) => {
                        md += &format!(
                            " {} | {} {} |",
                            pct(&r["accuracy"]),
                            pct(&r["minus_ground_truth"]),
                            mark(r)
                        )
                    }
                    None => md += " – | – |",
                }
            }
            md += "\n";
        }
        let pairs = sw["differences"].as_array().cloned().unwrap_or_default();
        if !pairs.is_empty() {
            md += "\nPaired differences between recipes, accuracy(a) − accuracy(b) (percentage points):\n\n| a | b |";
            for f in &fracs {
                md += &format!(" {:.0} % predicted |", 100.0 * (1.0 - f));
            }
            md += "\n|---|---|";
            md += &"---|".repeat(fracs.len());
            md += "\n";
            for (a, b) in &opts.comparisons {
                md += &format!("| {a} | {b} |");
                for f in &fracs {
                    let d = pairs.iter().find(|d| {
                        d["a"] == a.as_str()
                            && d["b"] == b.as_str()
                            && d["fraction"].as_f64() == Some(*f)
                    });
                    md += &match d {
                        Some(d) => format!(" {} {} |", pct(&d["difference"]), mark(d)),
                        None => " – |".into(),
                    };
                }
                md += "\n";
            }
        }
    }
    md
}

/// An interval in percent.
fn pct(v: &Value) -> String {
    let e = estimate_of(v);
    format!(
        "{:.1} [{:.1}, {:.1}]",
        100.0 * e.mean,
        100.0 * e.lo,
        100.0 * e.hi
    )
}

fn mark(d: &Value) -> &'static str {
    match d["supports"].as_str() {
        Some("a > b") => "+",
        Some("a < b") => "−",
        _ => "·",
    }
}

/// A figure's legend entry for a recipe of `config.recipes`: its name and how many runs it has.
fn series_label(rec: &Value) -> String {
    let name = rec["name"].as_str().unwrap_or("?");
    match rec["runs"].as_array().map_or(0, |r| r.len()) {
        1 => format!("{name} (1 run)"),
        seeds => format!("{name} ({seeds} seeds)"),
    }
}

fn write_outputs(out: &Path, json: &Value, md: &str, horizons: &[usize]) -> Result<()> {
    std::fs::create_dir_all(out).with_context(|| format!("{}: cannot create", out.display()))?;
    crate::io::remove_dead_temps(out);
    write_json_atomic(&out.join("study.json"), json)?;
    write_bytes_atomic(&out.join("study.md"), md.as_bytes())?;
    let mut series = vec![];
    for rec in json["config"]["recipes"]
        .as_array()
        .cloned()
        .unwrap_or_default()
    {
        let name = rec["name"].as_str().unwrap_or("?");
        let mut points = vec![];
        for &k in horizons {
            if let Some(row) = json["table"]
                .as_array()
                .and_then(|t| t.iter().find(|x| x["recipe"] == name && x["horizon"] == k))
            {
                points.push((k as f64, estimate_of(&row["estimates"]["delta_zero"])));
            }
        }
        series.push(Series {
            label: series_label(&rec),
            points,
        });
    }
    if let Some(sw) = json["sweep"].as_object() {
        figure3(out, json, sw)?;
    }
    line_plot_png(
        &out.join("figure1_delta_vs_horizon.png"),
        "Action sensitivity against horizon (mean, 95 % two-level bootstrap interval)",
        "horizon k (predicted frames)",
        "Δ = cos@k(GT actions) − cos@k(zero actions)",
        &series,
    )
}

/// figure3_task_match.png: accuracy (%) against the share predicted, one line per recipe (over
/// its seeds, two-level intervals), the head on ground-truth slots and chance as reference lines.
fn figure3(out: &Path, json: &Value, sw: &serde_json::Map<String, Value>) -> Result<()> {
    let pct_est = |v: &Value| {
        let e = estimate_of(v);
        Estimate {
            mean: 100.0 * e.mean,
            lo: 100.0 * e.lo,
            hi: 100.0 * e.hi,
            n: e.n,
        }
    };
    let rows = sw["table"].as_array().cloned().unwrap_or_default();
    let mut series = vec![];
    for rec in json["config"]["recipes"]
        .as_array()
        .cloned()
        .unwrap_or_default()
    {
        let name = rec["name"].as_str().unwrap_or("?");
        let mut points: Vec<(f64, Estimate)> = rows
            .iter()
            .filter(|r| r["recipe"] == name)
            .map(|r| {
                (
                    r["predicted_percent"].as_f64().unwrap_or(f64::NAN),
                    pct_est(&r["accuracy"]),
                )
            })
            .collect();
        points.sort_by(|a, b| a.0.total_cmp(&b.0));
        series.push(Series {
            label: series_label(&rec),
            points,
        });
    }
    let gt = pct_est(&sw["ground_truth"]);
    let chance = 100.0 * sw["chance"].as_f64().unwrap_or(0.25);
    let refs = [
        RefLine {
            label: Some(format!("ground-truth slots ({:.1} %)", gt.mean)),
            y: gt.mean,
        },
        RefLine {
            label: Some(format!("chance ({chance:.1} %)")),
            y: chance,
        },
    ];
    line_plot_png_with_refs(
        &out.join("figure3_task_match.png"),
        "Task-match accuracy against prediction horizon (mean, 95 % two-level interval)",
        "trajectory predicted (% of its frames)",
        "task-match accuracy (% of test trajectories)",
        &series,
        &refs,
    )
}
