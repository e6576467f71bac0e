//! The closed-loop report computed from the episodes' outcomes alone (docs/planning.md §4.2):
//! each row's success with its Wilson interval, the episodes brought closer and pushed away, the
//! final distance, the success per seed, the paired comparisons over the same episodes, the
//! markdown table and the success figure. `plan closed-loop` writes it after planning; `plan
//! combine` ([`combine`]) joins runs over disjoint seeds into the report that one run over all
//! of those seeds writes — so the three seeds of a ladder can run on three machines, or one
//! after another, and still be reported (and paired) as one.

use std::path::{Path, PathBuf};

use serde_json::{json, Value};

use crate::error::{bail, ensure, Context, Result};
use crate::formats::{REPORT_PLAN_CLOSED_LOOP, REPORT_PLAN_RECIPES};
use crate::io::{read_report_json, sha256_file, write_bytes_atomic, write_json_atomic};
use crate::report::plot::{interval_rows_png, IntervalRow, RefLine};
use crate::report::stats::{
    bootstrap_mean, estimate_of, interval_text, paired_bootstrap, Estimate, SeedPairing,
};
use crate::report::study::{two_level_mean, Recipe};

/// How much nearer its goal the task's object must end than it started for an episode to count
/// as brought closer (m), or farther to count as pushed away: above the few millimetres a
/// gripper brushing past leaves.
pub const CLOSER_BY: f64 = 0.005;

/// An episode's outcome.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct Outcome {
    /// Whether the task's object came within `tolerance` of its goal position at any step.
    pub success: bool,
    /// The first step at which the object was within tolerance.
    pub success_step: Option<usize>,
    /// Distance (m) of the object from its goal position after the budget's last step.
    pub final_distance: f64,
    /// Distance (m) of the object from its goal position at the start.
    pub initial_distance: f64,
    /// The largest |value| of any executed raw action (the world clamps to 1).
    #[serde(default)]
    pub max_abs_action: f64,
    /// With slot weights: the goal slot identified as the gripper's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gripper_slot: Option<usize>,
    /// The raw actions executed, one per environment step of the budget, as the world received
    /// them (it clamps each value to [−1, 1]): stepping the episode's start scene through them
    /// reproduces the episode, its success step and its final distance to the bit. Empty in
    /// reports written before they were recorded.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub actions: Vec<[f64; 7]>,
}

/// The 95 % Wilson score interval of `k` successes in `n` trials.
pub fn wilson(k: usize, n: usize) -> (f64, f64) {
    if n == 0 {
        return (f64::NAN, f64::NAN);
    }
    let (z, nf) = (1.959_963_984_540_054f64, n as f64);
    let p = k as f64 / nf;
    let d = 1.0 + z * z / nf;
    let c = (p + z * z / (2.0 * nf)) / d;
    let h = z * (p * (1.0 - p) / nf + z * z / (4.0 * nf * nf)).sqrt() / d;
    ((c - h).max(0.0), (c + h).min(1.0))
}

/// The evaluation as returned (and written to `out`).
pub struct ClosedLoopOutput {
    /// `closed_loop.json`: settings, inputs with their hashes, every episode's outcome and success
    /// rates with intervals per row.
    pub json: Value,
    /// `closed_loop.md`: the success-rate table.
    pub markdown: String,
}

/// The figure of the ladder: each row's success with its interval.
pub const SUCCESS_FIGURE: &str = "closed_loop_success.png";

/// One row of the report with its outcomes over every episode (seeds in order, then episodes).
pub(crate) struct RowOutcomes {
    /// The row's name (`random actions`, a checkpoint's name, …).
    pub name: String,
    /// `baseline`, `a`, `b` or `c`.
    pub rung: String,
    pub episodes: Vec<Outcome>,
    /// The number of plans per episode (empty for the baselines, which do not plan).
    pub plans: Vec<usize>,
}

/// The numbers of the report: `results` (one per row) and `paired` (the comparisons).
pub(crate) struct Summary {
    pub results: Vec<Value>,
    pub paired: Vec<Value>,
}

/// Every row's numbers and the paired comparisons: each planning row (a rung) against random
/// actions, every pair of world-model rows (the later minus the earlier), and rung (b) against
/// rung (a) and each world model against rung (b). The bootstrap
/// streams are seeded from the first seed, so a combined report equals one run's.
pub(crate) fn summarize(
    rows: &[RowOutcomes],
    seeds: &[u64],
    episodes_per_seed: usize,
    bootstrap: usize,
) -> Summary {
    let bseed = |tag: u64| seeds[0].wrapping_mul(1_000_003).wrapping_add(tag);
    let results: Vec<Value> = rows
        .iter()
        .enumerate()
        .map(|(i, r)| {
            let v = &r.episodes;
            let k = v.iter().filter(|x| x.success).count();
            let (lo, hi) = wilson(k, v.len());
            let d: Vec<f64> = v.iter().map(|x| x.final_distance).collect();
            let moved = |sign: f64| {
                v.iter()
                    .filter(|x| sign * (x.initial_distance - x.final_distance) > CLOSER_BY)
                    .count()
            };
            let per_seed: Vec<Value> = seeds
                .iter()
                .enumerate()
                .map(|(si, &seed)| {
                    let part = &v[si * episodes_per_seed..(si + 1) * episodes_per_seed];
                    let k = part.iter().filter(|x| x.success).count();
                    json!({"seed": seed, "successes": k, "success_rate": k as f64 / episodes_per_seed as f64})
                })
                .collect();
            json!({
                "policy": r.name, "rung": r.rung,
                "successes": k, "episodes": v.len(),
                "success_rate": {"mean": k as f64 / v.len() as f64, "lo": lo, "hi": hi, "interval": "95 % Wilson score"},
                "final_distance_m": bootstrap_mean(&d, bootstrap, bseed(i as u64)),
                "closer_episodes": moved(1.0), "farther_episodes": moved(-1.0),
                "per_seed": per_seed,
            })
        })
        .collect();
    let random = rows.iter().position(|r| r.name == "random actions");
    let mut pairs: Vec<(usize, usize)> = vec![];
    if let Some(b) = random {
        for (i, r) in rows.iter().enumerate() {
            if r.rung != "baseline" {
                pairs.push((i, b));
            }
        }
    }
    let of_rung =
        |rung: &str| -> Vec<usize> { (0..rows.len()).filter(|&i| rows[i].rung == rung).collect() };
    let models = of_rung("c");
    for (a, &i) in models.iter().enumerate() {
        for &j in &models[a + 1..] {
            pairs.push((j, i));
        }
    }
    // a rung against the one below it, where the report has both: the slot cost against the
    // true state on the true simulator (b − a), the world model against the true simulator under
    // the same slot cost (c − b), which is what the predictor costs the planner
    for &b in &of_rung("b") {
        for &a in &of_rung("a") {
            pairs.push((b, a));
        }
        for &c in &models {
            pairs.push((c, b));
        }
    }
    let paired = pairs
        .iter()
        .enumerate()
        .map(|(pi, &(i, j))| {
            let (a, b) = (&rows[i].episodes, &rows[j].episodes);
            let diff: Vec<f64> = a
                .iter()
                .zip(b)
                .map(|(x, y)| x.success as u8 as f64 - y.success as u8 as f64)
                .collect();
            let only = |p: &[Outcome], q: &[Outcome]| {
                p.iter()
                    .zip(q)
                    .filter(|(x, y)| x.success && !y.success)
                    .count()
            };
            json!({
                "a": rows[i].name, "b": rows[j].name,
                "success_difference": bootstrap_mean(&diff, bootstrap, bseed(1000 + pi as u64)),
                "interval": "95 % paired percentile bootstrap over episodes",
                "a_only": only(a, b), "b_only": only(b, a),
            })
        })
        .collect();
    Summary { results, paired }
}

fn num(v: &Value) -> f64 {
    v.as_f64().unwrap_or(f64::NAN)
}

/// `closed_loop.md`: the set-up (from the report's config), the table, the pairs.
pub(crate) fn markdown(
    config: &Value,
    s: &Summary,
    episodes: usize,
    redraws: u64,
    solved_at_start: u64,
) -> String {
    let u = |k: &str| config[k].as_u64().unwrap_or_default();
    let cem_text = |c: &Value| {
        format!(
            "{} × {}, {} elites",
            c["samples"], c["iterations"], c["elites"]
        )
    };
    let seeds: Vec<String> = config["seeds"]
        .as_array()
        .map(|a| a.iter().map(Value::to_string).collect())
        .unwrap_or_default();
    let protocol = config["protocol"].as_str().unwrap_or_default();
    let goal = if protocol == "dataset" {
        format!(
            "goal {} steps after a start in a held-out demo of {}–{} steps",
            config["goal_offset"], config["demo_steps"][0], config["demo_steps"][1]
        )
    } else {
        format!(
            "goal the scripted expert's frame after {} steps",
            config["demo_steps"]
        )
    };
    // each CEM that ran: the world models' only where a checkpoint row is in the report
    let mut cems = vec![];
    if s.results.iter().any(|r| r["rung"] == "c") {
        cems.push(format!("world-model CEM {}", cem_text(&config["cem"])));
    }
    if !config["true_state_cem"].is_null() {
        cems.push(format!(
            "true-state CEM {}",
            cem_text(&config["true_state_cem"])
        ));
    }
    if !config["slot_sim_cem"].is_null() {
        cems.push(format!(
            "slot-sim CEM {}",
            cem_text(&config["slot_sim_cem"])
        ));
    }
    let on = |b: bool| if b { "on" } else { "off" };
    let mut md = format!(
        "# Closed-loop planning in the synthetic world\n\nProtocol `{protocol}`: {} episodes per seed, seeds [{}], {} tasks; {goal}; eval budget {} steps, success radius {} m; horizon {} blocks of {} steps, {} block(s) executed per plan; {}; action bounds {}, one action per block {}. Success with 95 % Wilson intervals.\n\n| row | rung | success | successes | brought closer | pushed away | final distance (m) | per seed |\n|---|---|---|---|---|---|---|---|\n",
        u("episodes_per_seed"),
        seeds.join(", "),
        u("tasks"),
        u("eval_budget"),
        num(&config["tolerance_m"]),
        config["cem"]["horizon"],
        u("action_block"),
        u("receding_blocks"),
        cems.join(", "),
        on(!config["action_bounds"].is_null()),
        on(config["block_action"].as_bool().unwrap_or(false)),
    );
    for r in &s.results {
        let per: Vec<String> = r["per_seed"]
            .as_array()
            .map(|a| {
                a.iter()
                    .map(|p| format!("{:.2}", num(&p["success_rate"])))
                    .collect()
            })
            .unwrap_or_default();
        md.push_str(&format!(
            "| {} | {} | {} | {} of {episodes} | {} of {episodes} | {} | {} | {} |\n",
            r["policy"].as_str().unwrap_or_default(),
            r["rung"].as_str().unwrap_or_default(),
            interval_text(&r["success_rate"], 3, false),
            r["successes"],
            r["closer_episodes"],
            r["farther_episodes"],
            interval_text(&r["final_distance_m"], 4, false),
            per.join(" / "),
        ));
    }
    if !s.paired.is_empty() {
        md.push_str("\nPaired over the same episodes (success of a − success of b, 95 % paired bootstrap):\n\n| a | b | difference | a only | b only |\n|---|---|---|---|---|\n");
        for p in &s.paired {
            md.push_str(&format!(
                "| {} | {} | {} | {} | {} |\n",
                p["a"].as_str().unwrap_or_default(),
                p["b"].as_str().unwrap_or_default(),
                interval_text(&p["success_difference"], 3, true),
                p["a_only"],
                p["b_only"]
            ));
        }
    }
    if let Some(own) = config["row_settings"].as_object().filter(|m| !m.is_empty()) {
        let rows: Vec<String> = own
            .iter()
            .map(|(row, v)| {
                let kv: Vec<String> = v
                    .as_object()
                    .into_iter()
                    .flatten()
                    .map(|(k, x)| match x {
                        Value::String(t) => format!("{k} {t}"),
                        _ => format!("{k} {x}"),
                    })
                    .collect();
                format!("{row}: {}", kv.join(", "))
            })
            .collect();
        md.push_str(&format!(
            "\nRows joined from a run with settings of their own: {}.\n",
            rows.join("; ")
        ));
    }
    md.push_str(&format!(
        "\n{solved_at_start} of {episodes} episodes start with the task's object already within the radius; {redraws} draws were rejected for starting solved and drawn again. Brought closer (pushed away): the object ends more than {} mm nearer its goal (farther from it) than it started.\n",
        CLOSER_BY * 1e3
    ));
    md
}

/// closed_loop_success.png: every row's success with its 95 % Wilson interval, random actions'
/// upper bound as a reference line (a planner is above random where its whole interval lies
/// right of it).
pub(crate) fn draw_success(path: &Path, s: &Summary, episodes: usize) -> Result<()> {
    let rows: Vec<IntervalRow> = s
        .results
        .iter()
        .map(|r| {
            let rung = r["rung"].as_str().unwrap_or_default();
            let name = r["policy"].as_str().unwrap_or_default();
            IntervalRow {
                label: if rung == "baseline" {
                    name.to_string()
                } else {
                    format!("({rung}) {name}")
                },
                value: Estimate {
                    n: episodes,
                    ..estimate_of(&r["success_rate"])
                },
            }
        })
        .collect();
    let refs: Vec<RefLine> = s
        .results
        .iter()
        .filter(|r| r["policy"] == "random actions")
        .map(|r| RefLine {
            label: Some("random actions' upper bound".into()),
            y: num(&r["success_rate"]["hi"]),
        })
        .collect();
    interval_rows_png(
        path,
        &format!("Closed-loop success, {episodes} episodes (95 % Wilson intervals)"),
        "success rate",
        (0.0, 1.0),
        &rows,
        &refs,
    )
}

/// What a closed-loop report holds besides the outcomes: the settings, the inputs with their
/// hashes, the checkpoints, the episodes, the redraws and the episodes solved at their start.
pub(crate) struct ReportHead {
    pub config: Value,
    pub inputs: Value,
    pub checkpoints: Value,
    pub episodes: Vec<Value>,
    pub redraws: u64,
    pub solved_at_start: u64,
}

/// Summarizes the rows and writes `closed_loop.json` (with `extra`'s keys added),
/// `closed_loop.md` and the success figure into `out` — the one writer of the report, for a run
/// and for a combination of runs.
pub(crate) fn write_report(
    out: &Path,
    head: &ReportHead,
    rows: &[RowOutcomes],
    seeds: &[u64],
    episodes_per_seed: usize,
    bootstrap: usize,
    extra: Value,
) -> Result<ClosedLoopOutput> {
    let s = summarize(rows, seeds, episodes_per_seed, bootstrap);
    let n = head.episodes.len();
    let mut json = json!({
        "report": REPORT_PLAN_CLOSED_LOOP,
        "solved_at_start": head.solved_at_start,
        "redraws": head.redraws,
        "ljepa_version": env!("CARGO_PKG_VERSION"),
        "config": head.config,
        "inputs": head.inputs,
        "checkpoints": head.checkpoints,
        "episodes": head.episodes,
        "results": s.results,
        "paired": s.paired,
        "closer_by_m": CLOSER_BY,
        "outcomes": rows.iter().map(|r| json!({"policy": r.name, "episodes": r.episodes, "plans": r.plans})).collect::<Vec<_>>(),
    });
    if let (Some(m), Some(x)) = (json.as_object_mut(), extra.as_object()) {
        m.extend(x.clone());
    }
    let md = markdown(&head.config, &s, n, head.redraws, head.solved_at_start);
    std::fs::create_dir_all(out).with_context(|| format!("{}: cannot create", out.display()))?;
    write_json_atomic(&out.join("closed_loop.json"), &json)?;
    write_bytes_atomic(&out.join("closed_loop.md"), md.as_bytes())?;
    draw_success(&out.join(SUCCESS_FIGURE), &s, n)?;
    Ok(ClosedLoopOutput { json, markdown: md })
}

/// Reads `closed_loop.json` (or the folder holding it) with its rows' outcomes.
fn read_run(path: &Path) -> Result<(PathBuf, Value, Vec<RowOutcomes>)> {
    let file = if path.is_dir() {
        path.join("closed_loop.json")
    } else {
        path.to_path_buf()
    };
    let json = read_report_json(
        &file,
        REPORT_PLAN_CLOSED_LOOP,
        "a closed-loop report",
        "ljepa plan closed-loop",
    )?;
    let p = file.display();
    let results = json["results"]
        .as_array()
        .with_context(|| format!("{p}: no `results` list"))?;
    let outcomes = json["outcomes"]
        .as_array()
        .with_context(|| format!("{p}: no `outcomes` list"))?;
    ensure!(
        results.len() == outcomes.len(),
        "{p}: {} rows in `results` but {} in `outcomes`",
        results.len(),
        outcomes.len()
    );
    let n = json["episodes"].as_array().map_or(0, Vec::len);
    let mut rows = vec![];
    for (r, o) in results.iter().zip(outcomes) {
        let name = r["policy"].as_str().unwrap_or_default().to_string();
        ensure!(
            o["policy"] == r["policy"],
            "{p}: the outcomes' row {:?} does not match the results' {name:?}",
            o["policy"]
        );
        let episodes: Vec<Outcome> = serde_json::from_value(o["episodes"].clone())
            .with_context(|| format!("{p}: row {name:?}: the episodes' outcomes do not parse"))?;
        let plans: Vec<usize> = serde_json::from_value(o["plans"].clone())
            .with_context(|| format!("{p}: row {name:?}: `plans` is not a list of counts"))?;
        ensure!(
            episodes.len() == n && (plans.len() == n || plans.is_empty()),
            "{p}: row {name:?} has {} outcomes and {} plan counts for {n} episodes",
            episodes.len(),
            plans.len()
        );
        rows.push(RowOutcomes {
            name,
            rung: r["rung"].as_str().unwrap_or_default().to_string(),
            episodes,
            plans,
        });
    }
    Ok((file, json, rows))
}

/// `plan combine`: the reports of runs that differ only in their seeds, joined into one — the
/// episodes and outcomes of every seed in the order given, each row's numbers and the pairs
/// recomputed over all of them, the redraws summed. Refused unless every setting, input hash,
/// checkpoint and row agree and no seed repeats. Writes `closed_loop.json` (with
/// `combined_from`: each report's file, hash and seeds), `closed_loop.md` and
/// `closed_loop_success.png` to `out`; the episode strips stay in the runs' folders.
pub fn combine(reports: &[PathBuf], out: &Path) -> Result<ClosedLoopOutput> {
    let runs = read_runs(reports, out, ("combine", "combined"))?;
    let (first_file, first, _) = &runs[0];
    let base = without_keys(&first["config"], &["seeds"]);
    let mut seeds: Vec<u64> = vec![];
    for (file, json, rows) in &runs {
        let p = file.display();
        let cfg = without_keys(&json["config"], &["seeds"]);
        if cfg != base {
            bail!(
                "{p}: its settings differ from {}'s in {:?}; only runs that differ in their seeds can be combined",
                first_file.display(),
                differing_keys(&base, &cfg)
            );
        }
        for (key, what) in IDENTIFYING_INPUTS {
            let (a, b) = (
                input_identity(&json["inputs"], key),
                input_identity(&first["inputs"], key),
            );
            ensure!(
                a == b,
                "{p}: another {what} than {}'s ({a} against {b})",
                first_file.display()
            );
        }
        let cks = |j: &Value| -> Vec<Value> {
            j["checkpoints"]
                .as_array()
                .map(|a| a.iter().map(|c| c["sha256"].clone()).collect())
                .unwrap_or_default()
        };
        ensure!(
            cks(json) == cks(first),
            "{p}: other checkpoints than {}'s (the files' SHA-256 differ)",
            first_file.display()
        );
        let names = |r: &[RowOutcomes]| -> Vec<(String, String)> {
            r.iter().map(|x| (x.name.clone(), x.rung.clone())).collect()
        };
        ensure!(
            names(rows) == names(&runs[0].2),
            "{p}: its rows {:?} are not {}'s {:?}",
            names(rows),
            first_file.display(),
            names(&runs[0].2)
        );
        let these: Vec<u64> = serde_json::from_value(json["config"]["seeds"].clone())
            .with_context(|| format!("{p}: config.seeds is not a list of seeds"))?;
        for s in &these {
            ensure!(
                !seeds.contains(s),
                "{p}: seed {s} is in another report too; each seed may come from one run only"
            );
        }
        seeds.extend(these);
    }
    let per_seed = first["config"]["episodes_per_seed"]
        .as_u64()
        .with_context(|| format!("{}: no config.episodes_per_seed", first_file.display()))?
        as usize;
    let mut rows: Vec<RowOutcomes> = runs[0]
        .2
        .iter()
        .map(|r| RowOutcomes {
            name: r.name.clone(),
            rung: r.rung.clone(),
            episodes: vec![],
            plans: vec![],
        })
        .collect();
    let (mut episodes, mut redraws, mut solved) = (vec![], 0u64, 0u64);
    let mut from = vec![];
    for (file, json, run_rows) in &runs {
        for (row, r) in rows.iter_mut().zip(run_rows) {
            row.episodes.extend(r.episodes.iter().cloned());
            row.plans.extend(&r.plans);
        }
        episodes.extend(json["episodes"].as_array().into_iter().flatten().cloned());
        redraws += json["redraws"].as_u64().unwrap_or_default();
        solved += json["solved_at_start"].as_u64().unwrap_or_default();
        from.push(json!({
            "file": file.display().to_string(), "sha256": sha256_file(file)?,
            "seeds": json["config"]["seeds"],
        }));
    }
    ensure!(
        episodes.len() == seeds.len() * per_seed,
        "{}: {} episodes for {} seeds of {per_seed}",
        first_file.display(),
        episodes.len(),
        seeds.len()
    );
    let mut config = first["config"].clone();
    config["seeds"] = json!(seeds);
    let bootstrap = config["bootstrap_resamples"].as_u64().unwrap_or(1000) as usize;
    let head = ReportHead {
        config,
        inputs: first["inputs"].clone(),
        checkpoints: first["checkpoints"].clone(),
        episodes,
        redraws,
        solved_at_start: solved,
    };
    write_report(
        out,
        &head,
        &rows,
        &seeds,
        per_seed,
        bootstrap,
        json!({ "combined_from": from }),
    )
}

/// The reports `plan combine` or `plan join` (`verb`, and its past `made`) makes one of: at
/// least two, read whole, none of them in `out` (the report made of them must not overwrite one).
fn read_runs(
    reports: &[PathBuf],
    out: &Path,
    (verb, made): (&str, &str),
) -> Result<Vec<(PathBuf, Value, Vec<RowOutcomes>)>> {
    ensure!(
        reports.len() >= 2,
        "--report: give at least two closed-loop reports to {verb}"
    );
    let mut runs = vec![];
    for r in reports {
        runs.push(read_run(r)?);
    }
    if let Ok(out_dir) = std::fs::canonicalize(out) {
        for (file, _, _) in &runs {
            let dir = file.parent().filter(|d| !d.as_os_str().is_empty());
            let dir = std::fs::canonicalize(dir.unwrap_or(Path::new("."))).ok();
            ensure!(
                dir.as_ref() != Some(&out_dir),
                "--out {}: {} is in it; write the {made} report to another folder",
                out.display(),
                file.display()
            );
        }
    }
    Ok(runs)
}

/// The inputs that make two closed-loop reports comparable, with their names in a refusal.
const IDENTIFYING_INPUTS: [(&str, &str); 2] = [
    ("encoder", "encoder"),
    ("manifest_sha256", "slot folder manifest"),
];

/// What identifies input `key` of a report's `inputs`: the encoder by its file's hash (its path
/// may differ), the rest as recorded; null where the run had none.
fn input_identity<'a>(inputs: &'a Value, key: &str) -> &'a Value {
    match key {
        "encoder" => &inputs[key]["sha256"],
        _ => &inputs[key],
    }
}

/// A report's config without `keys`.
fn without_keys(config: &Value, keys: &[&str]) -> Value {
    let mut c = config.clone();
    if let Some(m) = c.as_object_mut() {
        for k in keys {
            m.remove(*k);
        }
    }
    c
}

/// The keys whose values differ between two configs (a key one lacks counts).
fn differing_keys(a: &Value, b: &Value) -> Vec<String> {
    let mut keys: Vec<String> = a
        .as_object()
        .into_iter()
        .flat_map(|m| m.keys())
        .chain(b.as_object().into_iter().flat_map(|m| m.keys()))
        .filter(|k| a[k.as_str()] != b[k.as_str()])
        .cloned()
        .collect();
    keys.sort();
    keys.dedup();
    keys
}

/// The settings that only some rungs' rows depend on, with those rungs: in a joined report each
/// comes from the run that contributed those rows (a run without a rung-(b) row still records
/// its unused slot-sim settings, null or default).
const RUNG_SETTINGS: &[(&str, &[&str])] = &[
    ("cem", &["c"]),
    ("cost", &["c"]),
    ("slot_weights", &["c"]),
    ("true_state_cem", &["a"]),
    ("slot_sim_cem", &["b"]),
    ("slot_sim_cost", &["b"]),
    ("slot_sim_encode_chunk", &["b"]),
    ("dtype", &["b", "c"]),
    ("matmul_kernel", &["b", "c"]),
];

/// The order of the rungs' rows in a report, as one run lists them.
fn rung_rank(rung: &str) -> usize {
    ["baseline", "a", "b", "c"]
        .iter()
        .position(|r| *r == rung)
        .unwrap_or(4)
}

/// `plan join`: the reports of runs over the same episodes with different rows — the ladder's
/// rungs run apart (rung (b) in one run, the world models in another) — joined into the report
/// that one run with every row writes: the rows in a run's order (baselines, a, b, c), each
/// row's numbers and the pairs recomputed, so rungs are paired over the same episodes. A row in
/// two reports (the baselines) must hold the same outcomes in both, which also checks that the
/// episodes are the same; every setting but those of [`RUNG_SETTINGS`] must agree, and each of
/// those is taken from the run that contributed its rungs' rows. Where two contributing runs
/// differ in one (another dtype, say), the first's goes into `config` and the other's rows
/// carry theirs in `config.row_settings`. Writes `closed_loop.json` (with `joined_from`: each
/// report's file, hash and the rows it gave), `closed_loop.md` and `closed_loop_success.png`.
pub fn join(reports: &[PathBuf], out: &Path) -> Result<ClosedLoopOutput> {
    let runs = read_runs(reports, out, ("join", "joined"))?;
    let (first_file, first, _) = &runs[0];
    let rung_keys: Vec<&str> = RUNG_SETTINGS.iter().map(|(k, _)| *k).collect();
    let base = without_keys(&first["config"], &rung_keys);
    let mut rows: Vec<RowOutcomes> = vec![];
    // for each row, the run it came from
    let mut origin: Vec<usize> = vec![];
    let mut from = vec![];
    let mut inputs = first["inputs"].clone();
    let mut checkpoints: Vec<Value> = vec![];
    for (ri, (file, json, run_rows)) in runs.iter().enumerate() {
        let p = file.display();
        let cfg = without_keys(&json["config"], &rung_keys);
        if cfg != base {
            bail!(
                "{p}: its settings differ from {}'s in {:?}; only runs over the same episodes can be joined (their rows' own settings aside: {rung_keys:?})",
                first_file.display(),
                differing_keys(&base, &cfg)
            );
        }
        for key in ["episodes", "redraws", "solved_at_start"] {
            ensure!(
                json[key] == first[key],
                "{p}: its `{key}` differ from {}'s; only runs over the same episodes can be joined",
                first_file.display()
            );
        }
        // the inputs: the encoder and the slot manifest those of plan combine where both runs
        // have one (a run without a world model or rung (b) loads no encoder); the rest, and
        // what an earlier run lacked, from the first run that has it (a slots path may be
        // spelled two ways for one folder)
        for (key, what) in IDENTIFYING_INPUTS {
            let (a, b) = (
                input_identity(&json["inputs"], key),
                input_identity(&inputs, key),
            );
            ensure!(
                a.is_null() || b.is_null() || a == b,
                "{p}: another {what} than {}'s ({a} against {b})",
                first_file.display()
            );
        }
        let (Some(have), Some(these)) = (inputs.as_object_mut(), json["inputs"].as_object()) else {
            bail!("{p}: no `inputs` object");
        };
        for (k, v) in these {
            let old = have.entry(k.clone()).or_insert(Value::Null);
            if old.is_null() {
                *old = v.clone();
            }
        }
        let mut gave = vec![];
        for r in run_rows {
            if let Some(i) = rows.iter().position(|x| x.name == r.name) {
                let same = rows[i].rung == r.rung
                    && serde_json::to_value(&rows[i].episodes).ok()
                        == serde_json::to_value(&r.episodes).ok();
                ensure!(
                    same,
                    "{p}: its row {:?} differs from {}'s row of that name; a row two reports share must hold the same outcomes",
                    r.name,
                    runs[origin[i]].0.display()
                );
                continue;
            }
            rows.push(RowOutcomes {
                name: r.name.clone(),
                rung: r.rung.clone(),
                episodes: r.episodes.clone(),
                plans: r.plans.clone(),
            });
            origin.push(ri);
            gave.push(r.name.clone());
        }
        ensure!(
            ri == 0 || !gave.is_empty(),
            "{p}: every row of it is in an earlier report already; it adds nothing to join"
        );
        for c in json["checkpoints"].as_array().into_iter().flatten() {
            if !checkpoints.iter().any(|x| x["sha256"] == c["sha256"]) {
                checkpoints.push(c.clone());
            }
        }
        from.push(json!({
            "file": file.display().to_string(), "sha256": sha256_file(file)?, "rows": gave,
        }));
    }
    // each rung's settings from the run that gave its rows; a second run's other value stays
    // with its rows
    let mut config = first["config"].clone();
    let mut row_settings = serde_json::Map::new();
    for (key, rungs) in RUNG_SETTINGS {
        let givers: Vec<(usize, &RowOutcomes)> = rows
            .iter()
            .enumerate()
            .filter(|(_, r)| rungs.contains(&r.rung.as_str()))
            .map(|(i, r)| (origin[i], r))
            .collect();
        let Some(&(chosen, _)) = givers.first() else {
            continue;
        };
        let value = runs[chosen].1["config"][*key].clone();
        for (run, r) in &givers {
            let theirs = &runs[*run].1["config"][*key];
            if *theirs != value {
                let entry = row_settings
                    .entry(r.name.clone())
                    .or_insert_with(|| json!({}));
                entry[*key] = theirs.clone();
            }
        }
        config[*key] = value;
    }
    if !row_settings.is_empty() {
        config["row_settings"] = Value::Object(row_settings);
    }
    // the rows in a run's order: baselines, then rungs a, b, c (the sort is stable, so within
    // a rung in the order given)
    rows.sort_by_key(|r| rung_rank(&r.rung));
    let seeds: Vec<u64> = serde_json::from_value(config["seeds"].clone()).with_context(|| {
        format!(
            "{}: config.seeds is not a list of seeds",
            first_file.display()
        )
    })?;
    let per_seed = config["episodes_per_seed"]
        .as_u64()
        .with_context(|| format!("{}: no config.episodes_per_seed", first_file.display()))?
        as usize;
    ensure!(
        !seeds.is_empty()
            && first["episodes"].as_array().map_or(0, Vec::len) == seeds.len() * per_seed,
        "{}: its episodes are not {per_seed} for each of its seeds {seeds:?}",
        first_file.display()
    );
    let bootstrap = config["bootstrap_resamples"].as_u64().unwrap_or(1000) as usize;
    let head = ReportHead {
        config,
        inputs,
        checkpoints: Value::Array(checkpoints),
        episodes: first["episodes"].as_array().cloned().unwrap_or_default(),
        redraws: first["redraws"].as_u64().unwrap_or_default(),
        solved_at_start: first["solved_at_start"].as_u64().unwrap_or_default(),
    };
    write_report(
        out,
        &head,
        &rows,
        &seeds,
        per_seed,
        bootstrap,
        json!({ "joined_from": from }),
    )
}

/// The settings of `plan recipes`.
#[derive(Debug, Clone)]
pub struct RecipeOptions {
    /// The closed-loop report (closed_loop.json, or the folder holding it).
    pub report: PathBuf,
    /// Recipes in table order, each one or more of the report's checkpoint rows (one per
    /// fine-tuning seed).
    pub recipes: Vec<Recipe>,
    /// Pairs (a, b) of recipe names: success(a) − success(b).
    pub comparisons: Vec<(String, String)>,
    /// Bootstrap resamples of every interval.
    pub resamples: usize,
    /// Seed of the resampling streams: recipe i uses seed + i, pair j seed + 1000 + j.
    pub seed: u64,
    /// Output folder: closed_loop_recipes.json and closed_loop_recipes.md.
    pub out: PathBuf,
}

/// `plan recipes`: a closed-loop report's checkpoint rows grouped into recipes (one row per
/// fine-tuning seed), each recipe's success with the two-level interval of `study compare`
/// (its seeds resampled, then the shared episodes) and every `comparisons` pair's difference,
/// the two recipes' seeds resampled independently and the episodes paired — so a difference
/// between recipes carries the fine-tuning seed's variation, not only the episodes'.
pub fn recipes(o: &RecipeOptions) -> Result<ClosedLoopOutput> {
    ensure!(
        !o.recipes.is_empty(),
        "--recipe: give at least one recipe (NAME=ROW[,ROW...])"
    );
    ensure!(o.resamples >= 1, "--resamples must be at least 1");
    let (file, _, rows) = read_run(&o.report)?;
    let p = file.display();
    let mut runs_of = vec![];
    for (i, r) in o.recipes.iter().enumerate() {
        ensure!(
            !o.recipes[..i].iter().any(|q| q.name == r.name),
            "--recipe {}: named twice",
            r.name
        );
        let mut runs = vec![];
        for name in &r.runs {
            let row = rows.iter().find(|x| &x.name == name).with_context(|| {
                format!(
                    "--recipe {}: {p} has no row {name:?} (its rows: {:?})",
                    r.name,
                    rows.iter().map(|x| x.name.as_str()).collect::<Vec<_>>()
                )
            })?;
            runs.push(
                row.episodes
                    .iter()
                    .map(|e| e.success as u8 as f64)
                    .collect::<Vec<f64>>(),
            );
        }
        runs_of.push(runs);
    }
    let index = |name: &str| -> Result<usize> {
        o.recipes
            .iter()
            .position(|r| r.name == name)
            .with_context(|| format!("--compare: no recipe {name:?} (give it with --recipe)"))
    };
    let mut table = vec![];
    for (i, (r, runs)) in o.recipes.iter().zip(&runs_of).enumerate() {
        let e = two_level_mean(runs, o.resamples, o.seed.wrapping_add(i as u64))?;
        table.push(json!({
            "recipe": r.name, "runs": r.runs,
            "successes_per_run": runs.iter().map(|x| x.iter().sum::<f64>() as u64).collect::<Vec<_>>(),
            "episodes": runs[0].len(),
            "success_rate": {"mean": e.mean, "lo": e.lo, "hi": e.hi},
        }));
    }
    let mut pairs = vec![];
    for (j, (a, b)) in o.comparisons.iter().enumerate() {
        let (ia, ib) = (index(a)?, index(b)?);
        let d = paired_bootstrap(
            &runs_of[ia],
            &runs_of[ib],
            SeedPairing::Independent,
            o.resamples,
            o.seed.wrapping_add(1000 + j as u64),
        )?;
        pairs.push(json!({"a": a, "b": b, "success_difference": d}));
    }
    let interval = "95 % two-level percentile bootstrap: a recipe's seeds (runs) resampled, then the episodes shared by every row";
    let json = json!({
        "report": REPORT_PLAN_RECIPES,
        "ljepa_version": env!("CARGO_PKG_VERSION"),
        "input": {"file": file.display().to_string(), "sha256": sha256_file(&file)?},
        "config": {
            "recipes": o.recipes.iter().map(|r| json!({"name": r.name, "runs": r.runs})).collect::<Vec<_>>(),
            "comparisons": o.comparisons, "resamples": o.resamples, "seed": o.seed,
            "seed_streams": "recipe i: seed + i; pair j: seed + 1000 + j",
            "interval": interval,
        },
        "recipes": table,
        "pairs": pairs,
    });
    let mut md = format!(
        "# Closed-loop success by recipe\n\n{} episodes of {p}; {interval}, {} resamples.\n\n| recipe | runs | successes per run | success |\n|---|---|---|---|\n",
        runs_of[0][0].len(),
        o.resamples
    );
    for r in &table {
        let per: Vec<String> = r["successes_per_run"]
            .as_array()
            .into_iter()
            .flatten()
            .map(Value::to_string)
            .collect();
        md.push_str(&format!(
            "| {} | {} | {} | {} |\n",
            r["recipe"].as_str().unwrap_or_default(),
            r["runs"].as_array().map_or(0, Vec::len),
            per.join(" / "),
            interval_text(&r["success_rate"], 3, false)
        ));
    }
    if !pairs.is_empty() {
        md.push_str("\n| a − b | difference in success |\n|---|---|\n");
        for q in &pairs {
            md.push_str(&format!(
                "| {} − {} | {} |\n",
                q["a"].as_str().unwrap_or_default(),
                q["b"].as_str().unwrap_or_default(),
                interval_text(&q["success_difference"], 3, true)
            ));
        }
    }
    std::fs::create_dir_all(&o.out)
        .with_context(|| format!("{}: cannot create", o.out.display()))?;
    write_json_atomic(&o.out.join("closed_loop_recipes.json"), &json)?;
    write_bytes_atomic(&o.out.join("closed_loop_recipes.md"), md.as_bytes())?;
    Ok(ClosedLoopOutput { json, markdown: md })
}
