//! The dashboard as the curation front end (docs/CURATION.md): the per-operator table of the
//! paper's user study, an episode's tags and edit history, and, on the service's pages, a
//! form that marks the episode invalid, deletes or restores it through the same route as the
//! API's (`PATCH /v1/episodes/{id}`), with a token the page asks for once and keeps in the
//! browser's session storage, sent as a bearer header (no cookie: no cross-site forgery).

use std::fmt::Write as _;

use touchline_analytics::GroupQuality;
use touchline_store::{EditEntry, EpisodeRecord};

use crate::html::escape;

/// Attempts, valid data, valid rate and length per system per operator, as the paper's user
/// study reports them (attempts: every recorded episode, failed and invalid ones included).
pub(crate) fn operators_table(groups: &[GroupQuality]) -> String {
    let mut out = String::from(
        "<table id=\"operators\"><thead><tr><th>system</th><th>operator</th><th title=\"every recorded episode, failed and invalid ones included\">attempts</th><th title=\"successful attempts whose trajectory passed ingest\">valid data</th><th>valid rate<span class=\"unit\">%</span></th><th>mean length<span class=\"unit\">s</span></th><th>recorded<span class=\"unit\">min</span></th><th title=\"the operator's usability rating of the system, 0 to 10 (touchline operators rate)\">satisfaction<span class=\"unit\">0-10</span></th></tr></thead><tbody>\n",
    );
    for g in groups {
        let _ = writeln!(
            out,
            "<tr data-system=\"{system}\" data-operator=\"{operator}\"><td>{system}</td><td>{operator}</td><td data-key=\"attempts\" data-value=\"{}\">{}</td><td data-key=\"valid\" data-value=\"{}\">{}</td><td data-key=\"valid_rate\" data-value=\"{}\">{:.0}</td><td data-key=\"mean_duration_s\" data-value=\"{}\">{:.1}</td><td data-key=\"minutes\" data-value=\"{}\">{:.1}</td><td data-key=\"satisfaction\" data-value=\"{}\">{}</td></tr>",
            g.attempts,
            g.attempts,
            g.valid,
            g.valid,
            g.valid_rate,
            g.valid_rate * 100.0,
            g.mean_duration_s,
            g.mean_duration_s,
            g.minutes,
            g.minutes,
            g.satisfaction.map_or("null".into(), |s| s.to_string()),
            g.satisfaction.map_or("-".into(), |s| format!("{s:.1}")),
            system = escape(g.system.as_deref().unwrap_or("(all)")),
            operator = escape(g.operator.as_deref().unwrap_or("(none)")),
        );
    }
    out.push_str("</tbody></table>\n");
    out
}

/// The episode's tags and edit history; with `edit_api` (the service's route, `{id}`
/// replaced), the edit form and its script.
pub(crate) fn curation_html(e: &EpisodeRecord, history: &[EditEntry], edit_api: Option<&str>) -> String {
    let mut out = String::from("<div class=\"curation\"><h3>Curation</h3><p id=\"tags\">tags: ");
    if e.tags.is_empty() {
        out.push_str("none");
    }
    for tag in &e.tags {
        let _ = write!(out, "<span class=\"tag\">{}</span> ", escape(tag));
    }
    out.push_str("</p>");
    if history.is_empty() {
        out.push_str("<p id=\"history-none\">No edit: as ingested.</p>");
    } else {
        out.push_str("<table id=\"history\"><thead><tr><th>version</th><th>when</th><th>who</th><th>edit</th><th>why</th></tr></thead><tbody>");
        for entry in history {
            let edit = serde_json::to_value(&entry.edit)
                .map(|v| v.to_string())
                .unwrap_or_default();
            let _ = write!(
                out,
                "<tr><td>{}</td><td>{}</td><td>{}</td><td><code>{}</code></td><td>{}</td></tr>",
                entry.version,
                entry.at.format("%Y-%m-%d %H:%M UTC"),
                escape(entry.author.as_deref().unwrap_or("")),
                escape(&edit),
                escape(entry.reason.as_deref().unwrap_or("")),
            );
        }
        out.push_str("</tbody></table>");
    }
    if let Some(template) = edit_api {
        let api = escape(&template.replace("{id}", e.id.as_str()));
        let _ = write!(
            out,
            "<form id=\"curate\" data-api=\"{api}\" onsubmit=\"return false\"><p><label id=\"token-field\">token (uploader or admin, kept for this browser session) <input id=\"curate-token\" type=\"password\" autocomplete=\"off\"></label></p><p><label>reason <input id=\"curate-reason\" size=\"40\"></label> <button type=\"button\" data-op=\"invalid\">mark invalid</button> <button type=\"button\" data-op=\"delete\">delete</button> <button type=\"button\" data-op=\"restore\">restore</button> <button type=\"button\" id=\"curate-forget\">forget token</button></p><p><output id=\"curate-result\"></output></p></form><script>{CURATE_SCRIPT}</script>"
        );
    }
    out.push_str("</div>");
    out
}

/// The form's script: no library, no cookie; the token is sent only to this page's own
/// origin, as a bearer header.
const CURATE_SCRIPT: &str = r#"(function () {
  const KEY = "touchline-token";
  const form = document.getElementById("curate");
  const tokenInput = document.getElementById("curate-token");
  const out = document.getElementById("curate-result");
  const field = document.getElementById("token-field");
  function show() { field.hidden = !!sessionStorage.getItem(KEY); }
  show();
  document.getElementById("curate-forget").addEventListener("click", function () {
    sessionStorage.removeItem(KEY); show(); out.textContent = "token forgotten";
  });
  form.addEventListener("click", async function (event) {
    const op = event.target.dataset && event.target.dataset.op;
    if (!op) { return; }
    if (tokenInput.value.trim()) { sessionStorage.setItem(KEY, tokenInput.value.trim()); tokenInput.value = ""; show(); }
    const token = sessionStorage.getItem(KEY);
    const reason = document.getElementById("curate-reason").value.trim();
    if (!token) { out.textContent = "give a token first"; return; }
    if (!reason && op !== "restore") { out.textContent = "give a reason"; return; }
    const edit = op === "invalid" ? { op: "set_valid", valid: false, reason: reason } : { op: op };
    out.textContent = "sending...";
    let response;
    try {
      response = await fetch(form.dataset.api, {
        method: "PATCH",
        headers: { "Authorization": "Bearer " + token, "Content-Type": "application/json" },
        body: JSON.stringify({ edit: edit, reason: reason || null }),
      });
    } catch (error) { out.textContent = "not sent: " + error; return; }
    const body = await response.json().catch(function () { return {}; });
    if (response.ok) {
      out.dataset.version = body.committed === null ? "" : String(body.committed);
      out.textContent = body.committed === null ? "nothing changed" : "committed as version " + body.committed;
    } else {
      if (response.status === 401) { sessionStorage.removeItem(KEY); show(); }
      out.textContent = response.status + ": " + (body.error || response.statusText);
    }
  });
})();"#;

#[cfg(test)]
mod tests {
    use super::*;
    use touchline_store::{EpisodeEdit, EpisodeId};

    fn card() -> (EpisodeRecord, Vec<EditEntry>) {
        (
            EpisodeRecord {
                id: EpisodeId::new("tacumi-abc-000").unwrap(),
                system: touchline_store::CollectionSystem::TacUmi,
                task: "wipe".into(),
                operator: None,
                source_sha256: String::new(),
                source_name: String::new(),
                fps: 30.0,
                frame_count: 3,
                duration_s: 0.1,
                arms: 1,
                valid: false,
                invalid_reason: Some("slipped".into()),
                success: None,
                joint_names: vec![],
                force_sensors: vec![],
                media_streams: vec![],
                quality: None,
                joint_quality: None,
                robot_type: None,
                recorded_state_names: None,
                recorded_action_names: None,
                tags: vec!["week-50".into()],
            },
            vec![EditEntry {
                version: 4,
                at: chrono_now(),
                author: Some("<ana>".into()),
                reason: Some("slipped".into()),
                edit: EpisodeEdit::SetValid {
                    valid: false,
                    reason: Some("slipped".into()),
                },
            }],
        )
    }

    fn chrono_now() -> chrono::DateTime<chrono::Utc> {
        chrono::DateTime::from_timestamp(1_766_000_000, 0).unwrap()
    }

    #[test]
    fn the_history_and_tags_show_escaped_and_the_form_only_where_there_is_a_route() {
        let (record, history) = card();
        let static_page = curation_html(&record, &history, None);
        assert!(static_page.contains("<span class=\"tag\">week-50</span>"));
        assert!(static_page.contains("&lt;ana&gt;") && !static_page.contains("<ana>"));
        assert!(static_page.contains("set_valid"), "{static_page}");
        assert!(!static_page.contains("<script") && !static_page.contains("<form"));
        let served = curation_html(&record, &history, Some("/v1/episodes/{id}"));
        assert!(served.contains("data-api=\"/v1/episodes/tacumi-abc-000\""), "{served}");
        assert!(served.contains("sessionStorage") && served.contains("Bearer"));
        assert!(!served.contains("cookie"));
    }
}
