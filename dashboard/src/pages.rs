//! The HTML of the dashboard's pages, with learning curves as inline SVG
//! (drawn by the browser, so no fonts are needed here).

use crate::jobs::{JobPage, JobRow};
use crate::runs::{eval_tasks, series, EpisodeSource, RunSummary, DESIGN_PNG, EVAL, TRAIN};
use percent_encoding::{utf8_percent_encode, AsciiSet, NON_ALPHANUMERIC};
use preco_telemetry::CsvTable;
use std::fmt::Write as _;
use std::path::Path;

/// Text made safe for HTML content and attribute values.
pub fn esc(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&#39;"),
            c => out.push(c),
        }
    }
    out
}

/// What a query value escapes: all but letters, digits and RFC 3986's
/// unreserved marks.
const QUERY_VALUE: &AsciiSet = &NON_ALPHANUMERIC
    .remove(b'-')
    .remove(b'_')
    .remove(b'.')
    .remove(b'~');

/// A query-string value.
fn q(s: &str) -> String {
    utf8_percent_encode(s, QUERY_VALUE).to_string()
}

fn rel_str(rel: &Path) -> String {
    let s = rel.to_string_lossy().to_string();
    if s.is_empty() {
        ".".into()
    } else {
        s
    }
}

fn num(v: Option<f64>) -> String {
    v.map_or("–".into(), |v| format!("{v:.3}"))
}

fn page(title: &str, refresh_s: u32, body: &str) -> String {
    format!(
        "<!doctype html><html><head><meta charset=\"utf-8\"><meta http-equiv=\"refresh\" content=\"{refresh_s}\">\
<title>{t}</title><style>\
body{{font-family:sans-serif;margin:1.5em;color:#222}}table{{border-collapse:collapse}}\
td,th{{padding:.3em .7em;border-bottom:1px solid #ddd;text-align:right}}td:first-child,th:first-child{{text-align:left}}\
img.body{{image-rendering:pixelated;height:3em}}svg{{background:#fafafa;border:1px solid #ddd}}\
</style></head><body>{body}</body></html>",
        t = esc(title)
    )
}

/// The index: every run, its progress and evaluations.
pub fn index(
    root: &Path,
    runs: &[RunSummary],
    unreadable: &[(String, String)],
    refresh_s: u32,
    coordinator: Option<&str>,
) -> String {
    let mut b = String::new();
    let _ = write!(
        b,
        "<h1>preco runs</h1><p>{} runs under <code>{}</code>; this page reloads every {refresh_s} s.</p>",
        runs.len(),
        esc(&root.display().to_string())
    );
    if let Some(address) = coordinator {
        let _ = write!(
            b,
            "<p><a href=\"jobs\">Cluster jobs</a> at <code>{}</code></p>",
            esc(address)
        );
    }
    b.push_str("<table><tr><th>run</th><th>rows</th><th>timesteps</th><th>last eval</th><th>best eval</th><th>updated</th><th>body</th></tr>");
    for r in runs {
        let rel = rel_str(&r.rel);
        let link = format!("run?path={}", q(&rel));
        let body = if r.has_design {
            format!(
                "<img class=\"body\" alt=\"best body\" src=\"file?path={}&amp;name={DESIGN_PNG}\">",
                q(&rel)
            )
        } else {
            String::new()
        };
        let _ = write!(
            b,
            "<tr><td><a href=\"{link}\">{}</a></td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{body}</td></tr>",
            esc(&rel),
            r.rows,
            r.timesteps.map_or("–".into(), |t| format!("{t:.0}")),
            num(r.last_eval),
            num(r.best_eval),
            r.idle_seconds.map_or("–".into(), |s| format!("{s} s ago")),
        );
    }
    b.push_str("</table>");
    if !unreadable.is_empty() {
        b.push_str("<h2>Not readable</h2><ul>");
        for (rel, why) in unreadable {
            let _ = write!(b, "<li><code>{}</code>: {}</li>", esc(rel), esc(why));
        }
        b.push_str("</ul>");
    }
    page("preco runs", refresh_s, &b)
}

/// The cluster's jobs: state, progress and last evaluation, newest change
/// first. `now_ms` is the time the listing was taken.
pub fn jobs(address: &str, rows: &[JobRow], now_ms: i64, refresh_s: u32) -> String {
    let mut b = String::new();
    let _ = write!(
        b,
        "<h1>Cluster jobs</h1><p>{} jobs at <code>{}</code>; this page reloads every {refresh_s} s. <a href=\".\">Runs</a></p>",
        rows.len(),
        esc(address)
    );
    b.push_str("<table><tr><th>job</th><th>kind</th><th>state</th><th>progress</th><th>last eval</th><th>tasks</th><th>updated</th></tr>");
    for j in rows {
        let progress = if j.iterations > 0 {
            format!(
                "<progress value=\"{}\" max=\"{}\"></progress> {}/{}",
                j.iteration, j.iterations, j.iteration, j.iterations
            )
        } else {
            j.iteration.to_string()
        };
        let state = if j.error.is_empty() {
            esc(j.state)
        } else {
            format!("{}: {}", esc(j.state), esc(&j.error))
        };
        let ago = (now_ms - j.updated_ms).max(0) / 1000;
        let _ = write!(
            b,
            "<tr><td><a href=\"job?id={}\"><code>{}</code></a></td><td>{}</td><td>{state}</td><td>{progress}</td><td>{}</td><td>{}</td><td>{ago} s ago</td></tr>",
            q(&j.job_id),
            esc(&j.job_id),
            esc(j.kind),
            num(j.last_eval),
            esc(&j.tasks.join(", ")),
        );
    }
    b.push_str("</table>");
    page("preco jobs", refresh_s, &b)
}

/// Curve colours, in the order the series are drawn.
const COLOURS: [&str; 6] = [
    "#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b",
];

/// An SVG line chart of `series` (label, points), x and y scaled to fit.
pub fn chart(series: &[(String, Vec<(f64, f64)>)], x_label: &str) -> String {
    let (w, h, m) = (720.0, 320.0, 50.0);
    let pts = series.iter().flat_map(|(_, p)| p.iter());
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for &(x, y) in pts {
        (x0, x1, y0, y1) = (x0.min(x), x1.max(x), y0.min(y), y1.max(y));
    }
    if x0 > x1 {
        return "<p>No values yet.</p>".into();
    }
    if x1 - x0 < 1e-12 {
        x1 = x0 + 1.0;
    }
    if y1 - y0 < 1e-12 {
        (y0, y1) = (y0 - 0.5, y1 + 0.5);
    }
    let sx = |x: f64| m + (x - x0) / (x1 - x0) * (w - 1.5 * m);
    let sy = |y: f64| h - m - (y - y0) / (y1 - y0) * (h - 1.5 * m);
    let mut s = format!("<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\">");
    let _ = write!(
        s,
        "<line x1=\"{m}\" y1=\"{b}\" x2=\"{r}\" y2=\"{b}\" stroke=\"#888\"/><line x1=\"{m}\" y1=\"{t}\" x2=\"{m}\" y2=\"{b}\" stroke=\"#888\"/>",
        b = h - m,
        r = w - 0.5 * m,
        t = 0.5 * m
    );
    for (y, anchor) in [(y0, h - m), (y1, 0.5 * m + 4.0)] {
        let _ = write!(
            s,
            "<text x=\"{}\" y=\"{anchor}\" font-size=\"11\" text-anchor=\"end\">{y:.3}</text>",
            m - 4.0
        );
    }
    for (x, anchor) in [(x0, "start"), (x1, "end")] {
        let _ = write!(
            s,
            "<text x=\"{}\" y=\"{}\" font-size=\"11\" text-anchor=\"{anchor}\">{x:.0}</text>",
            sx(x),
            h - m + 14.0
        );
    }
    let _ = write!(
        s,
        "<text x=\"{}\" y=\"{}\" font-size=\"11\" text-anchor=\"middle\">{}</text>",
        w / 2.0,
        h - m + 28.0,
        esc(x_label)
    );
    for (i, (label, p)) in series.iter().enumerate() {
        let colour = COLOURS[i % COLOURS.len()];
        let mut line = String::new();
        for &(x, y) in p {
            let _ = write!(line, "{:.1},{:.1} ", sx(x), sy(y));
        }
        let _ = write!(
            s,
            "<polyline fill=\"none\" stroke=\"{colour}\" stroke-width=\"1.5\" points=\"{}\"/>\
<text x=\"{}\" y=\"{}\" font-size=\"12\" fill=\"{colour}\">{}</text>",
            line.trim_end(),
            m + 8.0,
            0.5 * m + 14.0 * (i as f64 + 1.0),
            esc(label)
        );
    }
    s.push_str("</svg>");
    s
}

/// A run's or job's curves from its metrics table: the evaluation and
/// training returns (and each evaluated task's, when there are several),
/// then the design entropy.
fn curves(table: &CsvTable, eval_tasks: &[String]) -> String {
    let x_label = if table.column("timesteps").is_some() {
        "environment steps"
    } else {
        "row"
    };
    let mut b = String::from("<h2>Returns</h2>");
    let mut lines = vec![
        (
            "evaluation (argmax body, mean actions)".to_string(),
            series(table, EVAL),
        ),
        ("training (sampled)".to_string(), series(table, TRAIN)),
    ];
    if eval_tasks.len() > 1 {
        for t in eval_tasks {
            lines.push((
                format!("evaluation on {t}"),
                series(table, &format!("eval/{t}")),
            ));
        }
    }
    lines.retain(|(_, p)| !p.is_empty());
    b.push_str(&chart(&lines, x_label));
    let entropy = series(table, "design_entropy");
    if !entropy.is_empty() {
        b.push_str("<h2>Design entropy</h2>");
        b.push_str(&chart(
            &[("design entropy (nats)".to_string(), entropy)],
            x_label,
        ));
    }
    b
}

/// One cluster job: its state, and its curves from what its learner
/// reported; an evaluate job's results per task.
pub fn job(shown: &JobPage, refresh_s: u32) -> String {
    let j = &shown.row;
    let h = &shown.history;
    let mut b = format!(
        "<p><a href=\"jobs\">all jobs</a></p><h1>{}</h1><p>{} job, {}; {} of {} iterations; last evaluation {}; tasks {}.</p>",
        esc(&j.job_id),
        esc(j.kind),
        esc(j.state),
        j.iteration,
        j.iterations,
        num(j.last_eval),
        esc(&j.tasks.join(", "))
    );
    if !j.error.is_empty() {
        let _ = write!(b, "<p>Error: {}</p>", esc(&j.error));
    }
    if !h.table.rows.is_empty() {
        let _ = write!(
            b,
            "<p>{} iterations reported (the coordinator's record of what the learner sent; the job's <code>metrics.csv</code> artifact is the whole log).</p>",
            h.table.rows.len()
        );
        b.push_str(&curves(&h.table, &eval_tasks(&h.table)));
    }
    if let Some(last) = h.evaluations.last() {
        let _ = write!(
            b,
            "<h2>Last evaluation</h2><p>Iteration {}, mean return {:.3}.</p><table><tr><th>task</th><th>return</th></tr>",
            last.iteration, last.mean_return
        );
        for t in &last.tasks {
            let _ = write!(
                b,
                "<tr><td>{}</td><td>{:.3}</td></tr>",
                esc(&t.task),
                t.total_return
            );
        }
        b.push_str("</table>");
    }
    if h.table.rows.is_empty() && h.evaluations.is_empty() {
        b.push_str("<p>Nothing reported yet.</p>");
    }
    page(&j.job_id, refresh_s, &b)
}

/// One run: its curves, its best body, and links to its episodes.
pub fn run(
    summary: &RunSummary,
    table: &CsvTable,
    episodes: Option<&EpisodeSource>,
    refresh_s: u32,
) -> String {
    let rel = rel_str(&summary.rel);
    let mut b = format!(
        "<p><a href=\"./\">all runs</a></p><h1>{}</h1><p>{} rows, {} timesteps; last evaluation {}, best {}.</p>",
        esc(&rel),
        summary.rows,
        summary.timesteps.map_or("–".into(), |t| format!("{t:.0}")),
        num(summary.last_eval),
        num(summary.best_eval)
    );
    b.push_str(&curves(table, &summary.eval_tasks));
    if summary.has_design {
        let _ = write!(
            b,
            "<h2>Best body</h2><img class=\"body\" style=\"height:8em\" alt=\"best body\" src=\"file?path={}&amp;name={DESIGN_PNG}\">",
            q(&rel)
        );
    }
    let (tasks, what) = match episodes {
        Some(source @ EpisodeSource::Checkpoint) => (
            source.tasks(&summary.eval_tasks),
            "The deterministic evaluation episode of the latest checkpoint",
        ),
        Some(source @ EpisodeSource::GaBest { .. }) => (
            source.tasks(&summary.eval_tasks),
            "The best robot's deterministic episode, under the controller that earned its fitness",
        ),
        None => (Vec::new(), ""),
    };
    if !tasks.is_empty() {
        let _ = write!(
            b,
            "<h2>Episodes</h2><p>{what}, drawn when asked (as <code>preco render</code> draws it):</p><ul>"
        );
        for t in &tasks {
            let _ = write!(
                b,
                "<li><a href=\"episode.gif?path={}&amp;task={}\">{}</a></li>",
                q(&rel),
                q(t),
                esc(t)
            );
        }
        b.push_str("</ul>");
    }
    page(&rel, refresh_s, &b)
}
