//! Episode selections as text: a small expression language over the `episodes` table's
//! columns (`valid and system = "tacumi" and jerk_rms < 40`), parsed once into a typed syntax
//! tree and evaluated per episode. Implemented here, below every consumer, so that the CLI's
//! `--where`, the service (which builds without polars) and the exports evaluate one
//! language the same way. docs/QUERY.md is the reference.
//!
//! Grammar (keywords in any case):
//!
//! ```text
//! expr      := and ("or" and)*
//! and       := unary ("and" unary)*
//! unary     := "not" unary | "(" expr ")" | predicate
//! predicate := column                                   -- a boolean column
//!            | column op literal                        -- op: = == != <> < <= > >=
//!            | column ["not"] "in" "(" literal ("," literal)* ")"
//!            | column "is" ["not"] "null"
//!            | column ["not"] "contains" string         -- list columns
//! literal   := number | string | "true" | "false"      -- strings in '...' or "...",
//!                                                       -- the quote doubled inside
//! ```
//!
//! Comparisons follow SQL's three-valued logic: a comparison with a null value (an operator
//! not recorded, metrics not yet computed) is unknown, `not unknown` is unknown, and an
//! episode is selected only where the whole expression is true.

mod eval;
mod lexer;
mod parser;

use std::fmt;

pub use parser::{Column, ColumnKind, Comparison, Expr, Literal};

use crate::error::{Result, StoreError};
use crate::records::EpisodeRecord;

/// A parsed episode selection: the expression and the text it came from.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeQuery {
    text: String,
    expr: Expr,
}

impl EpisodeQuery {
    /// Parses `text`; an error names the position (1-based character), what was expected
    /// there and what was found.
    pub fn parse(text: &str) -> Result<Self> {
        let expr = parser::parse(text).map_err(|e| StoreError::Query {
            expression: text.to_owned(),
            position: e.position,
            expected: e.expected,
            got: e.got,
        })?;
        Ok(EpisodeQuery {
            text: text.to_owned(),
            expr,
        })
    }

    /// Whether `episode` is selected (the expression is true for it).
    pub fn matches(&self, episode: &EpisodeRecord) -> bool {
        eval::evaluate(&self.expr, episode) == Some(true)
    }

    /// The episodes of `episodes` it selects, in order; an empty selection is an error
    /// naming the expression (an export or a pair spec of nothing is a mistake).
    pub fn select<'a>(&self, episodes: &'a [EpisodeRecord], version: u64) -> Result<Vec<&'a EpisodeRecord>> {
        let selected: Vec<&EpisodeRecord> = episodes.iter().filter(|e| self.matches(e)).collect();
        if selected.is_empty() {
            return Err(StoreError::EmptySelection {
                expression: self.text.clone(),
                version,
                episodes: episodes.len(),
            });
        }
        Ok(selected)
    }

    /// The text as given.
    pub fn text(&self) -> &str {
        &self.text
    }

    /// The syntax tree.
    pub fn expr(&self) -> &Expr {
        &self.expr
    }
}

// The numbers of an expression are parsed from decimal text, never NaN: equality is total.
impl Eq for EpisodeQuery {}

impl std::str::FromStr for EpisodeQuery {
    type Err = StoreError;

    fn from_str(text: &str) -> Result<Self> {
        EpisodeQuery::parse(text)
    }
}

impl fmt::Display for EpisodeQuery {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.text)
    }
}

impl serde::Serialize for EpisodeQuery {
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> std::result::Result<S::Ok, S::Error> {
        serializer.serialize_str(&self.text)
    }
}

impl<'de> serde::Deserialize<'de> for EpisodeQuery {
    fn deserialize<D: serde::Deserializer<'de>>(deserializer: D) -> std::result::Result<Self, D::Error> {
        let text = String::deserialize(deserializer)?;
        EpisodeQuery::parse(&text).map_err(|e| serde::de::Error::custom(crate::error_line(&e)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ids::{CollectionSystem, EpisodeId};
    use crate::records::EpisodeQuality;

    fn episode(id: &str, system: CollectionSystem, jerk: Option<f64>, operator: Option<&str>) -> EpisodeRecord {
        EpisodeRecord {
            id: EpisodeId::new(id).unwrap(),
            system,
            task: "vase wiping".into(),
            operator: operator.map(str::to_owned),
            source_sha256: "0".repeat(64),
            source_name: format!("{id}.mcap"),
            fps: 30.0,
            frame_count: 300,
            duration_s: 10.0,
            arms: 1,
            valid: id != "bad",
            invalid_reason: (id == "bad").then(|| "a gap of 2.0 s".to_owned()),
            success: None,
            joint_names: vec![],
            force_sensors: vec!["left".into()],
            media_streams: vec![crate::ids::StreamName::new("wrist_cam").unwrap()],
            quality: jerk.map(|jerk_rms| EpisodeQuality {
                jerk_rms,
                ..Default::default()
            }),
            joint_quality: None,
            robot_type: None,
            recorded_state_names: None,
            recorded_action_names: None,
            tags: Vec::new(),
        }
    }

    fn ids(query: &str, episodes: &[EpisodeRecord]) -> Vec<String> {
        let query = EpisodeQuery::parse(query).unwrap();
        episodes
            .iter()
            .filter(|e| query.matches(e))
            .map(|e| e.id.as_str().to_owned())
            .collect()
    }

    #[test]
    fn selections_follow_the_columns_and_sqls_three_valued_logic() {
        let episodes = vec![
            episode("a", CollectionSystem::TacUmi, Some(10.0), Some("alice")),
            episode("b", CollectionSystem::TacUmi, Some(50.0), None),
            episode("c", CollectionSystem::SlamUmi, None, Some("bob")),
            episode("bad", CollectionSystem::VrTeleop, Some(5.0), Some("alice")),
        ];
        assert_eq!(ids("valid", &episodes), ["a", "b", "c"]);
        assert_eq!(ids("not valid", &episodes), ["bad"]);
        assert_eq!(ids("system = 'tacumi' and jerk_rms < 40", &episodes), ["a"]);
        assert_eq!(
            ids("jerk_rms >= 10 or system = \"slam-umi\"", &episodes),
            ["a", "b", "c"]
        );
        // Unknown (no metrics yet) is neither selected nor rejected by `not`.
        assert_eq!(ids("not jerk_rms < 40", &episodes), ["b"]);
        assert_eq!(ids("jerk_rms is null", &episodes), ["c"]);
        assert_eq!(ids("operator in ('alice', 'carol')", &episodes), ["a", "bad"]);
        assert_eq!(ids("operator not in ('alice')", &episodes), ["c"]);
        assert_eq!(
            ids("operator is not null and not (operator = 'bob')", &episodes),
            ["a", "bad"]
        );
        assert_eq!(
            ids("media_streams contains 'wrist_cam' and fps == 30", &episodes),
            ["a", "b", "c", "bad"]
        );
        assert_eq!(
            ids("force_sensors not contains 'right'", &episodes),
            ["a", "b", "c", "bad"]
        );
        assert_eq!(
            ids("(valid or jerk_rms < 6) and VALID = TRUE", &episodes),
            ["a", "b", "c"]
        );
        assert_eq!(
            ids(
                "episode_id <> 'a' and frame_count > 299.5 and duration_s <= 1e1",
                &episodes
            ),
            ["b", "c", "bad"]
        );
        assert_eq!(ids("invalid_reason = 'a gap of 2.0 s'", &episodes), ["bad"]);
    }

    #[test]
    fn an_empty_selection_is_an_error_naming_the_expression() {
        let episodes = vec![episode("a", CollectionSystem::TacUmi, Some(10.0), None)];
        let query = EpisodeQuery::parse("task = 'chip handover'").unwrap();
        let err = query.select(&episodes, 7).unwrap_err();
        let line = crate::error_line(&err);
        assert!(
            matches!(
                err,
                StoreError::EmptySelection {
                    version: 7,
                    episodes: 1,
                    ..
                }
            ),
            "{line}"
        );
        assert!(line.contains("task = 'chip handover'"), "{line}");
        let query = EpisodeQuery::parse("task = 'vase wiping'").unwrap();
        assert_eq!(query.select(&episodes, 7).unwrap().len(), 1);
    }

    #[test]
    fn errors_name_the_position_what_was_expected_and_what_came() {
        let cases = [
            ("valid and", 10, "a column"),
            ("jerk = 3", 1, "a column of the episodes table"),
            ("fps = 'thirty'", 7, "a number"),
            ("system < 3", 10, "a string"),
            ("valid = 1", 9, "true or false"),
            ("media_streams = 'x'", 15, "contains"),
            ("fps contains 'x'", 5, "a comparison"),
            ("(valid", 7, "`)`"),
            ("valid valid", 7, "`and`, `or` or the end"),
            ("task = 'open", 13, "a closing '"),
            ("operator in ()", 14, "a string"),
            ("fps > 1e999", 7, "a finite number"),
            ("", 1, "a column"),
        ];
        for (text, position, expected) in cases {
            match EpisodeQuery::parse(text) {
                Err(StoreError::Query {
                    position: got_position,
                    expected: got_expected,
                    ref expression,
                    ..
                }) => {
                    assert_eq!(
                        (got_position, expression.as_str()),
                        (position, text),
                        "{text}: {got_expected}"
                    );
                    assert!(got_expected.contains(expected), "{text}: expected {got_expected:?}");
                }
                other => panic!("{text}: {other:?}"),
            }
        }
        let line = crate::error_line(&EpisodeQuery::parse("fps = 'thirty'").unwrap_err());
        assert!(line.contains("character 7") && line.contains("'thirty'"), "{line}");
    }

    #[test]
    fn a_query_travels_as_its_text() {
        let query = EpisodeQuery::parse("valid and jerk_rms < 40").unwrap();
        let json = serde_json::to_string(&query).unwrap();
        assert_eq!(json, "\"valid and jerk_rms < 40\"");
        let back: EpisodeQuery = serde_json::from_str(&json).unwrap();
        assert_eq!(back, query);
        let bad = serde_json::from_str::<EpisodeQuery>("\"valid and\"").unwrap_err();
        assert!(bad.to_string().contains("character 10"), "{bad}");
    }
}
