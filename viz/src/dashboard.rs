//! The dashboard: one self-contained HTML page (no scripts, no network requests; the service's
//! drill-down adds one small script, its edit form: see `curation`), its charts drawn as SVG
//! on the server. It answers the paper's questions at a glance: the "User study"
//! table per collection system, the metric distributions side by side, the trajectories of
//! one task overlaid per system (top and side view), feasibility-score curves, and a drill-down
//! per episode with a link to its Rerun recording.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use touchline_analytics::{GroupBy, GroupQuality, aggregate};
use touchline_store::{CollectionSystem, EpisodeRecord, Store};
use touchline_transforms::{QualityOptions, quality_metrics};

use crate::error::{Result, VizError};
use crate::html::escape;
use crate::recording::{slug, system_rgb};
use crate::views::stored_scores;

/// One metric of the comparison table: its `GroupQuality` field, unit and definition
/// (docs/METRICS.md), and where there is one, its per-episode value.
#[derive(Clone, Copy)]
pub struct MetricRow {
    /// The field name in `/v1/quality` (`GroupQuality`).
    pub key: &'static str,
    /// Column heading.
    pub label: &'static str,
    /// Unit.
    pub unit: &'static str,
    /// Definition (the tooltip).
    pub definition: &'static str,
    /// Displayed value = API value times this (100 for a fraction shown in %).
    pub scale: f64,
    /// The group's value.
    pub group: fn(&GroupQuality) -> Option<f64>,
    /// The episode's value, for the distribution charts.
    pub episode: Option<fn(&EpisodeRecord) -> Option<f64>>,
}

impl std::fmt::Debug for MetricRow {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MetricRow")
            .field("key", &self.key)
            .finish_non_exhaustive()
    }
}

macro_rules! q {
    ($field:ident) => {
        Some(|e: &EpisodeRecord| e.quality.as_ref().map(|q| q.$field as f64))
    };
}

impl MetricRow {
    /// Every column of the table, in the order of the paper's user study then the metrics.
    pub const ALL: &'static [MetricRow] = &[
        MetricRow {
            key: "attempts",
            label: "attempts",
            unit: "episodes",
            definition: "episodes in the group, failed attempts included: the paper's Attempts",
            scale: 1.0,
            group: |g| Some(f64::from(g.attempts)),
            episode: None,
        },
        MetricRow {
            key: "valid",
            label: "valid data",
            unit: "episodes",
            definition: "episodes usable as demonstrations (no tracking loss beyond the ingest gap limit, not a failed attempt): the paper's Valid Data",
            scale: 1.0,
            group: |g| Some(f64::from(g.valid)),
            episode: None,
        },
        MetricRow {
            key: "valid_rate",
            label: "valid rate",
            unit: "%",
            definition: "Valid Data / Attempts: the paper's Valid Rate",
            scale: 100.0,
            group: |g| Some(g.valid_rate),
            episode: None,
        },
        MetricRow {
            key: "minutes",
            label: "length",
            unit: "min",
            definition: "total duration of the group's episodes: the paper's Length",
            scale: 1.0,
            group: |g| Some(g.minutes),
            episode: None,
        },
        MetricRow {
            key: "lost_fraction",
            label: "tracking lost",
            unit: "%",
            definition: "frames whose tracking is lost (measured where the source flags it, inferred from jumps and frozen poses where it does not) / frames; mean over episodes",
            scale: 100.0,
            group: |g| Some(g.lost_fraction),
            episode: Some(|e| e.quality.as_ref().map(|q| q.lost_fraction)),
        },
        MetricRow {
            key: "interpolated_fraction",
            label: "interpolated",
            unit: "%",
            definition: "frames whose pose was interpolated across a short gap / frames; mean over episodes",
            scale: 100.0,
            group: |g| Some(g.interpolated_fraction),
            episode: Some(|e| e.quality.as_ref().map(|q| q.interpolated_fraction)),
        },
        MetricRow {
            key: "speed_outliers_per_min",
            label: "jump outliers",
            unit: "1/min",
            definition: "steps faster than 2 m/s plus steps whose low-passed acceleration exceeds 10 m/s^2 (on the 30 Hz analysis clock), per minute of data",
            scale: 1.0,
            group: |g| Some(g.speed_outliers_per_min),
            episode: Some(|e| {
                e.quality
                    .as_ref()
                    .map(|q| f64::from(q.speed_outliers) / (e.duration_s / 60.0).max(f64::MIN_POSITIVE))
            }),
        },
        MetricRow {
            key: "jerk_rms",
            label: "jerk",
            unit: "m/s^3",
            definition: "RMS of the third finite difference of the positions on the 30 Hz analysis clock (Flash and Hogan 1985); mean over episodes",
            scale: 1.0,
            group: |g| Some(g.jerk_rms),
            episode: q!(jerk_rms),
        },
        MetricRow {
            key: "sparc",
            label: "smoothness (SPARC)",
            unit: "-",
            definition: "spectral arc length of the speed profile (Balasubramanian et al. 2015); closer to 0 is smoother; mean over episodes",
            scale: 1.0,
            group: |g| Some(g.sparc),
            episode: q!(sparc),
        },
        MetricRow {
            key: "idle_fraction",
            label: "hesitation",
            unit: "%",
            definition: "frames of the middle 80 % with speed below 1 cm/s and angular speed below 0.05 rad/s; mean over episodes",
            scale: 100.0,
            group: |g| Some(g.idle_fraction),
            episode: Some(|e| e.quality.as_ref().map(|q| q.idle_fraction)),
        },
        MetricRow {
            key: "consistency",
            label: "consistency",
            unit: "-",
            definition: "cross-demo consistency: DTW distance of each task's trajectories to their medoid over the mean path length, averaged over tasks; lower is more consistent",
            scale: 1.0,
            group: |g| g.consistency,
            episode: None,
        },
    ];
}

/// One episode as the page draws it.
#[derive(Debug, Clone)]
pub struct EpisodeCard {
    /// Its row, with metrics.
    pub record: EpisodeRecord,
    /// The first arm's path in the frame of its start pose (m), at most 300 points.
    pub path: Vec<[f64; 3]>,
    /// Feasibility score against its own observation per scored frame.
    pub scores: Vec<(u32, f32)>,
    /// Mean feasibility score per observation offset (frames), where scored.
    pub by_offset: Vec<(i32, f64)>,
    /// Its edits, oldest first (docs/CURATION.md).
    pub history: Vec<touchline_store::EditEntry>,
}

/// Everything the page shows, gathered once (the service and the CLI draw the same data).
#[derive(Debug, Clone, Default)]
pub struct DashboardData {
    /// Page title (the store's location).
    pub title: String,
    /// The store version shown.
    pub version: u64,
    /// `/v1/quality?by=system` of that version.
    pub systems: Vec<GroupQuality>,
    /// `/v1/quality?by=system-and-task`.
    pub system_tasks: Vec<GroupQuality>,
    /// Every episode.
    pub episodes: Vec<EpisodeCard>,
    /// Link of an episode's drill-down, `{id}` replaced (the service: its own page; a static
    /// file: an anchor of the same page, whose sections are then included).
    pub episode_href: String,
    /// Link of an episode's Rerun recording, `{id}` replaced; none: no link.
    pub recording_href: Option<String>,
    /// Attempts, valid data and length per system per operator (the paper's user study).
    pub operators: Vec<GroupQuality>,
    /// The edit route of an episode, `{id}` replaced (the service's pages); none: the
    /// drill-down shows the edit history without the edit form.
    pub edit_api: Option<String>,
}

/// Reads what the page shows of `version` (the latest if `None`). Reads only: missing
/// metrics are computed in memory, never committed.
pub async fn dashboard_data(store: &Store, version: Option<u64>) -> Result<DashboardData> {
    let version = match version {
        Some(v) => v,
        None => store.latest_version().await?,
    };
    let run = quality_metrics(
        store,
        &QualityOptions {
            version: Some(version),
            ..Default::default()
        },
    )
    .await?;
    let analytics = |e: touchline_analytics::AnalyticsError| VizError::Analytics(e.to_string());
    // polars' aggregates are CPU work: a CPU task, off the runtime (a server's) threads.
    let (run, systems, system_tasks, operators) =
        touchline_store::spawn_cpu("the dashboard's quality aggregates", move || {
            let systems = aggregate(&run, GroupBy::System)?;
            let system_tasks = aggregate(&run, GroupBy::SystemAndTask)?;
            let operators = aggregate(&run, GroupBy::SystemAndOperator)?;
            Ok::<_, touchline_analytics::AnalyticsError>((run, systems, system_tasks, operators))
        })
        .await?
        .map_err(analytics)?;
    let snapshot = store.snapshot(Some(version)).await?;
    let mut operators = operators;
    touchline_analytics::add_ratings(&mut operators, &snapshot.operator_ratings()?);
    let mut episodes = Vec::with_capacity(run.episodes.len());
    for record in run.episodes {
        let tracks = snapshot.arm_tracks(&record.id).await?;
        let poses: Vec<_> = tracks
            .iter()
            .filter_map(|f| f.first().and_then(|a| a.base_from_ee))
            .collect();
        let step = poses.len().div_ceil(300).max(1);
        let path = match poses.first().map(|p| p.inverse()) {
            Some(start_from_base) => poses
                .iter()
                .step_by(step)
                .map(|base_from_ee| {
                    let v = (start_from_base * base_from_ee).translation.vector;
                    [v.x, v.y, v.z]
                })
                .collect(),
            None => Vec::new(),
        };
        let stored = stored_scores(&snapshot, &record.id).await?;
        let scores = stored.as_ref().map(|s| s.own()).unwrap_or_default();
        let by_offset = stored.as_ref().map(|s| s.mean_by_offset()).unwrap_or_default();
        let history = snapshot
            .curation(&record.id)
            .map(|c| c.history.clone())
            .unwrap_or_default();
        episodes.push(EpisodeCard {
            record,
            path,
            scores,
            by_offset,
            history,
        });
    }
    episodes.sort_by(|a, b| {
        (a.record.system, &a.record.task, &a.record.id).cmp(&(b.record.system, &b.record.task, &b.record.id))
    });
    Ok(DashboardData {
        title: store.location().to_owned(),
        version,
        systems,
        system_tasks,
        episodes,
        episode_href: "#episode-{id}".into(),
        recording_href: None,
        operators,
        edit_api: None,
    })
}

fn fmt_value(v: Option<f64>) -> String {
    match v {
        Some(v) if v.is_finite() => {
            // Counts and anything over 100 need no decimals.
            if (v.fract() == 0.0 && v.abs() < 1e9) || v.abs() >= 100.0 {
                format!("{v:.0}")
            } else if v.abs() >= 1.0 {
                format!("{v:.2}")
            } else {
                format!("{v:.3}")
            }
        }
        _ => "-".into(),
    }
}

/// The machine-readable value of a cell (`data-value`), as the API's JSON writes it, so that
/// a test can compare the page with `/v1/quality` exactly.
fn data_value(v: Option<f64>) -> String {
    match v {
        Some(v) if v.is_finite() => format!("{v}"),
        _ => "null".into(),
    }
}

fn hex([r, g, b]: [u8; 3]) -> String {
    format!("#{r:02x}{g:02x}{b:02x}")
}

fn system_of(name: Option<&str>) -> Option<CollectionSystem> {
    name.and_then(|n| n.parse().ok())
}

const STYLE: &str = "body{font-family:system-ui,sans-serif;margin:2em;color:#222}table{border-collapse:collapse;margin:1em 0}td,th{padding:4px 10px;border-bottom:1px solid #ddd;text-align:right}th{cursor:help;vertical-align:bottom}td:first-child,th:first-child{text-align:left}.unit{display:block;font-weight:normal;color:#777;font-size:85%}.charts{display:flex;flex-wrap:wrap;gap:1em}figure{margin:0}figcaption{font-size:90%;color:#444}.swatch{display:inline-block;width:10px;height:10px;margin-right:4px}section.episode{border-top:2px solid #eee;margin-top:2em}";

/// Renders the whole page.
pub fn dashboard_html(data: &DashboardData) -> String {
    let mut page = String::new();
    let title = escape(&data.title);
    let _ = write!(
        page,
        "<!doctype html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><link rel=\"icon\" href=\"data:,\"><title>touchline: {title}</title><style>{STYLE}</style></head>\n<body><h1>touchline: {title}</h1><p>store version <span id=\"version\">{}</span>; every motion metric on the same 30 Hz analysis clock, so the systems compare.</p>\n",
        data.version
    );
    page.push_str(&legend(
        data.systems.iter().filter_map(|g| system_of(g.system.as_deref())),
    ));
    page.push_str("<h2>Collection systems</h2>\n");
    page.push_str(&groups_table("systems", &data.systems, false));
    page.push_str("<h2>Per task</h2>\n");
    page.push_str(&groups_table("system-tasks", &data.system_tasks, true));
    page.push_str("<h2>Per operator</h2>\n");
    page.push_str(&crate::curation::operators_table(&data.operators));
    page.push_str("<h2>Distributions per system</h2>\n<div class=\"charts\" id=\"distributions\">\n");
    for metric in MetricRow::ALL {
        if let Some(value) = metric.episode {
            page.push_str(&distribution_svg(metric, value, &data.episodes));
        }
    }
    page.push_str("</div>\n<h2>Trajectories per task, aligned at the start pose</h2>\n<div class=\"charts\" id=\"trajectories\">\n");
    let mut tasks: BTreeMap<&str, Vec<&EpisodeCard>> = BTreeMap::new();
    for card in data.episodes.iter().filter(|c| c.path.len() > 1) {
        tasks.entry(card.record.task.as_str()).or_default().push(card);
    }
    for (task, cards) in &tasks {
        for (view, axes) in [("top view (x, y)", (0, 1)), ("side view (x, z)", (0, 2))] {
            page.push_str(&trajectory_svg(
                &format!("{task}: {view}"),
                &format!("trajectory-{}-{}", slug(task), axes.1),
                cards,
                axes,
            ));
        }
    }
    page.push_str("</div>\n");
    let scored: Vec<&EpisodeCard> = data.episodes.iter().filter(|c| !c.scores.is_empty()).collect();
    page.push_str("<h2>Feasibility scores</h2>\n");
    if scored.is_empty() {
        page.push_str("<p id=\"feasibility-none\">No episode of this version has stored scores (<code>touchline score</code>).</p>\n");
    } else {
        page.push_str("<div class=\"charts\">\n");
        page.push_str(&offset_svg(
            "mean score of the recorded action against the observation at each offset (s): the true pairing is 0",
            "feasibility-by-offset",
            &scored,
        ));
        page.push_str(&scores_svg(
            "score of the recorded action against its own observation",
            "feasibility",
            &scored,
        ));
        page.push_str("</div>\n");
    }
    page.push_str("<h2>Episodes</h2>\n");
    page.push_str(&episodes_table(data));
    if data.episode_href.starts_with('#') {
        for card in &data.episodes {
            page.push_str(&episode_section(data, card));
        }
    }
    page.push_str("</body></html>\n");
    page
}

/// The drill-down page of one episode (the service's `/dashboard/episodes/{id}`).
pub fn episode_html(data: &DashboardData, card: &EpisodeCard) -> String {
    format!(
        "<!doctype html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><link rel=\"icon\" href=\"data:,\"><title>touchline: {id}</title><style>{STYLE}</style></head>\n<body><p><a href=\"../../dashboard\">all systems</a></p>{}</body></html>\n",
        episode_section(data, card),
        id = escape(card.record.id.as_str()),
    )
}

fn legend(systems: impl IntoIterator<Item = CollectionSystem>) -> String {
    let mut out = String::from("<p class=\"legend\">");
    for system in CollectionSystem::present(systems) {
        let _ = write!(
            out,
            "<span class=\"swatch\" style=\"background:{}\"></span>{} &nbsp; ",
            hex(system_rgb(system)),
            system.as_str()
        );
    }
    out.push_str("</p>\n");
    out
}

fn groups_table(id: &str, groups: &[GroupQuality], with_task: bool) -> String {
    let mut out = format!("<table id=\"{id}\"><thead><tr><th>system</th>");
    if with_task {
        out.push_str("<th>task</th>");
    }
    for m in MetricRow::ALL {
        let _ = write!(
            out,
            "<th title=\"{}\" data-key=\"{}\">{}<span class=\"unit\">{}</span></th>",
            escape(m.definition),
            m.key,
            escape(m.label),
            escape(m.unit)
        );
    }
    out.push_str("</tr></thead><tbody>\n");
    for g in groups {
        let system = g.system.as_deref().unwrap_or("(all)");
        let _ = write!(out, "<tr data-system=\"{}\"", escape(system));
        if with_task {
            let _ = write!(out, " data-task=\"{}\"", escape(g.task.as_deref().unwrap_or("")));
        }
        let colour = system_of(g.system.as_deref())
            .map(|s| hex(system_rgb(s)))
            .unwrap_or_else(|| "#999".into());
        let _ = write!(
            out,
            "><td><span class=\"swatch\" style=\"background:{colour}\"></span>{}</td>",
            escape(system)
        );
        if with_task {
            let _ = write!(out, "<td>{}</td>", escape(g.task.as_deref().unwrap_or("")));
        }
        for m in MetricRow::ALL {
            let v = (m.group)(g);
            let _ = write!(
                out,
                "<td data-key=\"{}\" data-value=\"{}\">{}</td>",
                m.key,
                data_value(v),
                fmt_value(v.map(|v| v * m.scale))
            );
        }
        out.push_str("</tr>\n");
    }
    out.push_str("</tbody></table>\n");
    out
}

const W: f64 = 360.0;
const H: f64 = 220.0;
const PAD: f64 = 36.0;

/// Maps `[lo, hi]` onto `[a, b]` (a flat range to its middle).
fn scale(v: f64, lo: f64, hi: f64, a: f64, b: f64) -> f64 {
    if hi > lo {
        a + (v - lo) / (hi - lo) * (b - a)
    } else {
        (a + b) / 2.0
    }
}

fn range(values: impl Iterator<Item = f64>) -> Option<(f64, f64)> {
    values.filter(|v| v.is_finite()).fold(None, |acc, v| {
        Some(acc.map_or((v, v), |(lo, hi): (f64, f64)| (lo.min(v), hi.max(v))))
    })
}

fn svg_open(id: &str, caption: &str) -> String {
    format!(
        "<figure><svg id=\"{id}\" xmlns=\"http://www.w3.org/2000/svg\" width=\"{W}\" height=\"{H}\" viewBox=\"0 0 {W} {H}\" role=\"img\" aria-label=\"{c}\"><rect width=\"{W}\" height=\"{H}\" fill=\"#fafafa\"/>",
        c = escape(caption)
    )
}

fn svg_close(caption: &str) -> String {
    format!("</svg><figcaption>{}</figcaption></figure>\n", escape(caption))
}

fn axis_labels(out: &mut String, lo: f64, hi: f64, unit: &str) {
    let _ = write!(
        out,
        "<text x=\"4\" y=\"{:.0}\" font-size=\"10\">{}</text><text x=\"4\" y=\"{:.0}\" font-size=\"10\">{}</text><text x=\"4\" y=\"12\" font-size=\"10\" fill=\"#777\">{}</text>",
        H - PAD,
        fmt_value(Some(lo)),
        PAD + 4.0,
        fmt_value(Some(hi)),
        escape(unit)
    );
}

/// One metric: a column of dots per system (one per episode) and its median as a bar.
fn distribution_svg(metric: &MetricRow, value: fn(&EpisodeRecord) -> Option<f64>, cards: &[EpisodeCard]) -> String {
    let id = format!("dist-{}", metric.key);
    let caption = format!("{} ({}) per episode", metric.label, metric.unit);
    let mut out = svg_open(&id, &caption);
    let points: Vec<(CollectionSystem, f64)> = cards
        .iter()
        .filter_map(|c| {
            value(&c.record)
                .filter(|v| v.is_finite())
                .map(|v| (c.record.system, v * metric.scale))
        })
        .collect();
    let (lo, hi) = range(points.iter().map(|p| p.1)).unwrap_or((0.0, 1.0));
    axis_labels(&mut out, lo, hi, metric.unit);
    // A column per system the data has: every system alike, a lab's own included.
    let systems = CollectionSystem::present(cards.iter().map(|c| c.record.system));
    let column = (W - 2.0 * PAD) / systems.len().max(1) as f64;
    for (i, system) in systems.into_iter().enumerate() {
        let cx = PAD + column * (i as f64 + 0.5);
        let colour = hex(system_rgb(system));
        let mut values: Vec<f64> = points.iter().filter(|p| p.0 == system).map(|p| p.1).collect();
        for (k, v) in values.iter().enumerate() {
            // A fixed spread instead of random jitter: the page is the same on every load.
            let dx = ((k % 7) as f64 - 3.0) * 4.0;
            let _ = write!(
                out,
                "<circle class=\"point\" data-system=\"{}\" cx=\"{:.1}\" cy=\"{:.1}\" r=\"3\" fill=\"{colour}\" fill-opacity=\"0.6\"><title>{}</title></circle>",
                system.as_str(),
                cx + dx,
                scale(*v, lo, hi, H - PAD, PAD),
                fmt_value(Some(*v))
            );
        }
        values.sort_by(f64::total_cmp);
        if let Some(median) = values.get(values.len() / 2) {
            let y = scale(*median, lo, hi, H - PAD, PAD);
            let _ = write!(
                out,
                "<line x1=\"{:.1}\" x2=\"{:.1}\" y1=\"{y:.1}\" y2=\"{y:.1}\" stroke=\"{colour}\" stroke-width=\"3\"/>",
                cx - 20.0,
                cx + 20.0
            );
        }
        let _ = write!(
            out,
            "<text x=\"{cx:.1}\" y=\"{:.0}\" font-size=\"11\" text-anchor=\"middle\">{}</text>",
            H - 12.0,
            system.as_str()
        );
    }
    out.push_str(&svg_close(&caption));
    out
}

fn polyline(points: impl Iterator<Item = (f64, f64)>) -> String {
    let mut s = String::new();
    for (x, y) in points {
        let _ = write!(s, "{x:.1},{y:.1} ");
    }
    s
}

/// Paths of one task, each system's in its colour, projected on two axes at one scale.
fn trajectory_svg(caption: &str, id: &str, cards: &[&EpisodeCard], (a, b): (usize, usize)) -> String {
    let mut out = svg_open(id, caption);
    let get = |p: &[f64; 3], i: usize| p.get(i).copied().unwrap_or(0.0);
    let xs = range(cards.iter().flat_map(|c| c.path.iter().map(|p| get(p, a)))).unwrap_or((0.0, 1.0));
    let ys = range(cards.iter().flat_map(|c| c.path.iter().map(|p| get(p, b)))).unwrap_or((0.0, 1.0));
    // One scale for both axes, so shapes are not distorted.
    let span = (xs.1 - xs.0).max(ys.1 - ys.0).max(1e-6);
    let (cx, cy) = ((xs.0 + xs.1) / 2.0, (ys.0 + ys.1) / 2.0);
    let side = (H - 2.0 * PAD).min(W - 2.0 * PAD);
    // The last drawn is on top: TacUMI's paths over the others.
    for card in cards.iter().rev() {
        let colour = hex(system_rgb(card.record.system));
        let pts = polyline(card.path.iter().map(|p| {
            (
                W / 2.0 + (get(p, a) - cx) / span * side,
                H / 2.0 - (get(p, b) - cy) / span * side,
            )
        }));
        let _ = write!(
            out,
            "<polyline class=\"path\" data-system=\"{}\" data-episode=\"{}\" points=\"{pts}\" fill=\"none\" stroke=\"{colour}\" stroke-width=\"1.2\" stroke-opacity=\"0.8\"><title>{}</title></polyline>",
            card.record.system.as_str(),
            escape(card.record.id.as_str()),
            escape(card.record.id.as_str())
        );
    }
    let _ = write!(
        out,
        "<text x=\"4\" y=\"{:.0}\" font-size=\"10\" fill=\"#777\">{} cm across</text>",
        H - 6.0,
        fmt_value(Some(span * 100.0))
    );
    out.push_str(&svg_close(caption));
    out
}

/// The appendix figure: per system, the mean score by observation offset (seconds on each
/// episode's own clock), averaged over its scored episodes.
fn offset_svg(caption: &str, id: &str, cards: &[&EpisodeCard]) -> String {
    let mut out = svg_open(id, caption);
    // Per system: offset (ms, exact per clock) -> (sum, count).
    type Curve = std::collections::BTreeMap<i64, (f64, usize)>;
    let mut by_system: Vec<(CollectionSystem, Curve)> = Vec::new();
    for system in CollectionSystem::present(cards.iter().map(|c| c.record.system)) {
        let mut curve = std::collections::BTreeMap::new();
        for card in cards.iter().filter(|c| c.record.system == system) {
            for &(offset, score) in &card.by_offset {
                let ms = (1000.0 * f64::from(offset) / card.record.fps.max(1e-9)).round() as i64;
                let slot = curve.entry(ms).or_insert((0.0, 0));
                slot.0 += score;
                slot.1 += 1;
            }
        }
        by_system.push((system, curve));
    }
    let means = || {
        by_system
            .iter()
            .flat_map(|(_, c)| c.values().map(|(s, n)| s / (*n).max(1) as f64))
    };
    let (lo, hi) = range(means()).unwrap_or((0.0, 1.0));
    let (first, last) = range(by_system.iter().flat_map(|(_, c)| c.keys().map(|&k| k as f64))).unwrap_or((-1.0, 1.0));
    axis_labels(&mut out, lo, hi, "cosine");
    for (system, curve) in &by_system {
        let colour = hex(system_rgb(*system));
        let pts = polyline(curve.iter().map(|(&ms, (s, n))| {
            (
                scale(ms as f64, first, last, PAD, W - 8.0),
                scale(s / (*n).max(1) as f64, lo, hi, H - PAD, PAD),
            )
        }));
        let _ = write!(
            out,
            "<polyline class=\"by-offset\" data-system=\"{}\" points=\"{pts}\" fill=\"none\" stroke=\"{colour}\" stroke-width=\"2\"/>",
            escape(system.as_str())
        );
    }
    let zero = scale(0.0, first, last, PAD, W - 8.0);
    let _ = write!(
        out,
        "<line x1=\"{zero:.1}\" y1=\"{PAD:.0}\" x2=\"{zero:.1}\" y2=\"{:.0}\" stroke=\"#bbb\" stroke-dasharray=\"3,3\"/>\
         <text x=\"{PAD:.0}\" y=\"{:.0}\" font-size=\"10\">{:+.1} s</text><text x=\"{:.0}\" y=\"{:.0}\" font-size=\"10\" text-anchor=\"end\">{:+.1} s</text>",
        H - PAD,
        H - 12.0,
        first / 1000.0,
        W - 8.0,
        H - 12.0,
        last / 1000.0
    );
    out.push_str(&svg_close(caption));
    out
}

/// Score curves over the frame index, one per scored episode.
fn scores_svg(caption: &str, id: &str, cards: &[&EpisodeCard]) -> String {
    let mut out = svg_open(id, caption);
    let (lo, hi) = range(cards.iter().flat_map(|c| c.scores.iter().map(|s| f64::from(s.1)))).unwrap_or((0.0, 1.0));
    let last = cards
        .iter()
        .flat_map(|c| c.scores.iter().map(|s| s.0))
        .max()
        .unwrap_or(1)
        .max(1);
    axis_labels(&mut out, lo, hi, "cosine");
    for card in cards {
        let colour = hex(system_rgb(card.record.system));
        let pts = polyline(card.scores.iter().map(|(f, s)| {
            (
                scale(f64::from(*f), 0.0, f64::from(last), PAD, W - 8.0),
                scale(f64::from(*s), lo, hi, H - PAD, PAD),
            )
        }));
        let _ = write!(
            out,
            "<polyline class=\"scores\" data-episode=\"{}\" points=\"{pts}\" fill=\"none\" stroke=\"{colour}\" stroke-width=\"1\"/>",
            escape(card.record.id.as_str())
        );
    }
    let _ = write!(
        out,
        "<text x=\"{:.0}\" y=\"{:.0}\" font-size=\"10\" text-anchor=\"end\">frame {last}</text>",
        W - 8.0,
        H - 12.0
    );
    out.push_str(&svg_close(caption));
    out
}

fn href(template: &str, card: &EpisodeCard) -> String {
    escape(&template.replace("{id}", card.record.id.as_str()))
}

fn episodes_table(data: &DashboardData) -> String {
    let mut out = String::from(
        "<table id=\"episodes\"><thead><tr><th>episode</th><th>system</th><th>task</th><th>valid</th><th>frames</th><th>s</th><th>jerk<span class=\"unit\">m/s^3</span></th><th>SPARC</th><th>lost<span class=\"unit\">%</span></th></tr></thead><tbody>\n",
    );
    for card in &data.episodes {
        let e = &card.record;
        let q = e.quality.as_ref();
        let _ = writeln!(
            out,
            "<tr data-episode=\"{id}\"><td><a class=\"drill\" href=\"{}\">{id}</a></td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{:.1}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
            href(&data.episode_href, card),
            e.system.as_str(),
            escape(&e.task),
            if e.valid { "yes" } else { "no" },
            e.frame_count,
            e.duration_s,
            fmt_value(q.map(|q| q.jerk_rms)),
            fmt_value(q.map(|q| q.sparc)),
            fmt_value(q.map(|q| q.lost_fraction * 100.0)),
            id = escape(e.id.as_str()),
        );
    }
    out.push_str("</tbody></table>\n");
    out
}

fn episode_section(data: &DashboardData, card: &EpisodeCard) -> String {
    let e = &card.record;
    let id = escape(e.id.as_str());
    let mut out = format!(
        "<section class=\"episode\" id=\"episode-{id}\"><h2>{id}</h2><p>{} &middot; {} &middot; {} frames at {:.2} fps &middot; {}</p>",
        e.system.as_str(),
        escape(&e.task),
        e.frame_count,
        e.fps,
        if e.valid {
            "valid".to_owned()
        } else {
            format!("invalid: {}", escape(e.invalid_reason.as_deref().unwrap_or("?")))
        }
    );
    if let Some(template) = &data.recording_href {
        let _ = write!(
            out,
            "<p><a class=\"recording\" href=\"{}\" download>Rerun recording (.rrd)</a></p>",
            href(template, card)
        );
    }
    out.push_str("<table class=\"metrics\"><tbody>");
    for m in MetricRow::ALL {
        if let Some(value) = m.episode {
            let v = value(e);
            let _ = write!(
                out,
                "<tr><th title=\"{}\">{} ({})</th><td data-key=\"{}\" data-value=\"{}\">{}</td></tr>",
                escape(m.definition),
                escape(m.label),
                escape(m.unit),
                m.key,
                data_value(v),
                fmt_value(v.map(|v| v * m.scale))
            );
        }
    }
    out.push_str("</tbody></table>");
    out.push_str(&crate::curation::curation_html(
        &card.record,
        &card.history,
        data.edit_api.as_deref(),
    ));
    out.push_str("<div class=\"charts\">");
    if card.path.len() > 1 {
        out.push_str(&trajectory_svg(
            "top view (x, y)",
            &format!("episode-{id}-top"),
            &[card],
            (0, 1),
        ));
        out.push_str(&trajectory_svg(
            "side view (x, z)",
            &format!("episode-{id}-side"),
            &[card],
            (0, 2),
        ));
    }
    if !card.scores.is_empty() {
        out.push_str(&scores_svg(
            "feasibility score",
            &format!("episode-{id}-scores"),
            &[card],
        ));
    }
    out.push_str("</div></section>\n");
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use touchline_store::{EpisodeId, EpisodeQuality};

    fn group(system: &str, valid_rate: f64, jerk: f64) -> GroupQuality {
        GroupQuality {
            system: Some(system.into()),
            task: None,
            operator: None,
            attempts: 4,
            failed_attempts: 0,
            valid: 3,
            valid_rate,
            minutes: 1.5,
            mean_duration_s: 22.5,
            lost_fraction: 0.0125,
            interpolated_fraction: 0.0,
            longest_gap_s: 0.2,
            speed_outliers_per_min: 2.0,
            hampel_outliers_per_min: 1.0,
            jerk_rms: jerk,
            sparc: -2.5,
            idle_fraction: 0.1,
            gripper_noise_mm: 0.1,
            consistency: None,
            joint_jerk_rms: f64::NAN,
            joint_sparc: f64::NAN,
            joint_idle_fraction: f64::NAN,
            joint_consistency: None,
            satisfaction: None,
        }
    }

    fn card(system: CollectionSystem, id: &str, task: &str, jerk: f64) -> EpisodeCard {
        EpisodeCard {
            record: EpisodeRecord {
                id: EpisodeId::new(id.to_owned()).unwrap(),
                system,
                task: task.into(),
                operator: None,
                source_sha256: String::new(),
                source_name: String::new(),
                fps: 30.0,
                frame_count: 90,
                duration_s: 3.0,
                arms: 1,
                valid: true,
                invalid_reason: None,
                success: None,
                joint_names: vec![],
                force_sensors: vec![],
                media_streams: vec![],
                quality: Some(EpisodeQuality {
                    jerk_rms: jerk,
                    lost_fraction: 0.25,
                    ..Default::default()
                }),
                joint_quality: None,
                robot_type: None,
                recorded_state_names: None,
                recorded_action_names: None,
                tags: Vec::new(),
            },
            path: vec![[0.0, 0.0, 0.0], [0.1, 0.05, 0.02], [0.2, 0.0, 0.04]],
            scores: vec![(0, 0.1), (1, 0.3)],
            by_offset: vec![(-3, 0.2), (0, 0.6), (3, 0.25)],
            history: Vec::new(),
        }
    }

    fn data() -> DashboardData {
        DashboardData {
            title: "lab <store>".into(),
            version: 7,
            systems: vec![group("slam-umi", 0.75, 512.25), group("tacumi", 1.0, 210.5)],
            system_tasks: vec![],
            episodes: vec![
                card(CollectionSystem::TacUmi, "tacumi-a-000", "vase wiping", 200.0),
                card(CollectionSystem::SlamUmi, "slam-umi-b-000", "vase wiping", 500.0),
            ],
            episode_href: "#episode-{id}".into(),
            recording_href: Some("rec/{id}.rrd".into()),
            operators: vec![],
            edit_api: None,
        }
    }

    #[test]
    fn the_operator_table_counts_as_the_user_study_does() {
        let mut g = group("tacumi", 0.8, 1.0);
        g.operator = Some("Ada & Bo".into());
        let table = crate::curation::operators_table(std::slice::from_ref(&g));
        assert!(table.contains("Ada &amp; Bo"), "{table}");
        assert!(table.contains(&format!(
            "data-key=\"attempts\" data-value=\"{0}\">{0}</td>",
            g.attempts
        )));
        assert!(
            table.contains("data-key=\"valid_rate\" data-value=\"0.8\">80</td>"),
            "{table}"
        );
    }

    #[test]
    fn the_table_carries_the_api_values_units_and_definitions() {
        let page = dashboard_html(&data());
        assert!(page.contains("lab &lt;store&gt;") && !page.contains("lab <store>"));
        assert!(page.contains("<span id=\"version\">7</span>"));
        // The API's values verbatim in data-value, scaled only for display.
        assert!(
            page.contains("data-key=\"valid_rate\" data-value=\"0.75\">75</td>"),
            "{page}"
        );
        assert!(page.contains("data-key=\"jerk_rms\" data-value=\"512.25\">512</td>"));
        assert!(page.contains("data-key=\"lost_fraction\" data-value=\"0.0125\">1.25</td>"));
        assert!(page.contains("data-key=\"consistency\" data-value=\"null\">-</td>"));
        assert!(page.contains("data-key=\"attempts\" data-value=\"4\">4</td>"));
        for m in MetricRow::ALL {
            assert!(
                page.contains(&format!(
                    "<th title=\"{}\" data-key=\"{}\">",
                    escape(m.definition),
                    m.key
                )),
                "{}",
                m.key
            );
        }
    }

    #[test]
    fn every_chart_is_drawn_with_one_mark_per_episode() {
        let page = dashboard_html(&data());
        for id in [
            "dist-jerk_rms",
            "dist-sparc",
            "dist-lost_fraction",
            "trajectory-vase_wiping-1",
            "trajectory-vase_wiping-2",
            "feasibility",
            "feasibility-by-offset",
        ] {
            assert!(page.contains(&format!("<svg id=\"{id}\"")), "{id}");
        }
        // The score-by-offset curve: one line per system, the true pairing (0 s) marked.
        let by_offset = &page[page.find("<svg id=\"feasibility-by-offset\"").unwrap()..];
        let by_offset = &by_offset[..by_offset.find("</svg>").unwrap()];
        assert_eq!(by_offset.matches("<polyline class=\"by-offset\"").count(), 2);
        assert!(
            by_offset.contains("-0.1 s") && by_offset.contains("+0.1 s"),
            "{by_offset}"
        );
        let jerk = &page[page.find("<svg id=\"dist-jerk_rms\"").unwrap()..];
        let jerk = &jerk[..jerk.find("</svg>").unwrap()];
        assert_eq!(jerk.matches("<circle class=\"point\"").count(), 2);
        assert!(jerk.contains("data-system=\"tacumi\"") && jerk.contains("data-system=\"slam-umi\""));
        // Both paths span 20 cm along x; both views share that scale.
        let overview = &page[page.find("id=\"trajectories\"").unwrap()..];
        let overview = &overview[..overview.find("</div>").unwrap()];
        assert_eq!(overview.matches(">20 cm across<").count(), 2);
        // A lost fraction of 0.25 is drawn and labelled as 25 %.
        let lost = &page[page.find("<svg id=\"dist-lost_fraction\"").unwrap()..];
        assert!(lost[..lost.find("</svg>").unwrap()].contains("<title>25</title>"));
    }

    #[test]
    fn drill_downs_link_their_section_and_recording() {
        let page = dashboard_html(&data());
        assert!(page.contains("<a class=\"drill\" href=\"#episode-tacumi-a-000\">"));
        assert!(page.contains("<section class=\"episode\" id=\"episode-tacumi-a-000\">"));
        assert!(page.contains("href=\"rec/tacumi-a-000.rrd\" download"));
        // Served pages link elsewhere and leave the sections to their own pages.
        let mut served = data();
        served.episode_href = "/dashboard/episodes/{id}".into();
        let page = dashboard_html(&served);
        assert!(page.contains("href=\"/dashboard/episodes/slam-umi-b-000\""));
        assert!(!page.contains("<section class=\"episode\""));
        let one = episode_html(&served, &served.episodes[0]);
        assert!(one.contains("id=\"episode-tacumi-a-000-top\"") && one.contains("id=\"episode-tacumi-a-000-scores\""));
    }

    #[test]
    fn values_format_by_magnitude() {
        assert_eq!(fmt_value(Some(4.0)), "4");
        assert_eq!(fmt_value(Some(512.25)), "512");
        assert_eq!(fmt_value(Some(2.345)), "2.35");
        assert_eq!(fmt_value(Some(0.01234)), "0.012");
        assert_eq!(fmt_value(Some(f64::NAN)), "-");
        assert_eq!(fmt_value(None), "-");
    }
}
