//! Evaluating a selection on one episode, in SQL's three-valued logic (`None`: unknown).

use super::parser::{Column, Comparison, Expr, Literal};
use crate::records::EpisodeRecord;

/// A column's value in one episode.
enum Value<'a> {
    Null,
    Text(&'a str),
    Number(f64),
    Bool(bool),
}

fn value(column: Column, e: &EpisodeRecord) -> Value<'_> {
    let number = |n: Option<f64>| n.map_or(Value::Null, Value::Number);
    let quality = |f: fn(&crate::records::EpisodeQuality) -> f64| number(e.quality.as_ref().map(f));
    let joint = |f: fn(&crate::records::JointQuality) -> f64| number(e.joint_quality.as_ref().map(f));
    match column {
        Column::EpisodeId => Value::Text(e.id.as_str()),
        Column::System => Value::Text(e.system.as_str()),
        Column::Task => Value::Text(&e.task),
        Column::Operator => e.operator.as_deref().map_or(Value::Null, Value::Text),
        Column::SourceSha256 => Value::Text(&e.source_sha256),
        Column::SourceName => Value::Text(&e.source_name),
        Column::Fps => Value::Number(e.fps),
        Column::FrameCount => Value::Number(f64::from(e.frame_count)),
        Column::DurationS => Value::Number(e.duration_s),
        Column::Arms => Value::Number(f64::from(e.arms)),
        Column::Valid => Value::Bool(e.valid),
        Column::InvalidReason => e.invalid_reason.as_deref().map_or(Value::Null, Value::Text),
        Column::Success => e.success.map_or(Value::Null, Value::Bool),
        // List columns take only `contains` (the parser checks), answered by `contains`.
        Column::JointNames | Column::ForceSensors | Column::MediaStreams | Column::Tags => Value::Null,
        Column::LostFraction => quality(|q| q.lost_fraction),
        Column::InterpolatedFraction => quality(|q| q.interpolated_fraction),
        Column::LongestGapS => quality(|q| q.longest_gap_s),
        Column::SpeedOutliers => quality(|q| f64::from(q.speed_outliers)),
        Column::HampelOutliers => quality(|q| f64::from(q.hampel_outliers)),
        Column::JerkRms => quality(|q| q.jerk_rms),
        Column::Sparc => quality(|q| q.sparc),
        Column::IdleFraction => quality(|q| q.idle_fraction),
        Column::GripperNoiseMm => quality(|q| q.gripper_noise_mm),
        Column::PathLengthM => quality(|q| q.path_length_m),
        Column::JointJerkRms => joint(|q| q.jerk_rms),
        Column::JointSparc => joint(|q| q.sparc),
        Column::JointIdleFraction => joint(|q| q.idle_fraction),
        Column::JointPathLengthRad => joint(|q| q.path_length_rad),
    }
}

fn compare(value: &Value<'_>, op: Comparison, literal: &Literal) -> Option<bool> {
    let ordering = match (value, literal) {
        (Value::Null, _) => return None,
        (Value::Text(a), Literal::Str(b)) => a.cmp(&b.as_str()),
        (Value::Bool(a), Literal::Bool(b)) => a.cmp(b),
        // NaN (a metric that could not be computed) compares as unknown, as null does.
        (Value::Number(a), Literal::Num(b)) => a.partial_cmp(b)?,
        // The parser only builds comparisons of a column with a value of its type.
        _ => return None,
    };
    Some(match op {
        Comparison::Eq => ordering.is_eq(),
        Comparison::Ne => ordering.is_ne(),
        Comparison::Lt => ordering.is_lt(),
        Comparison::Le => ordering.is_le(),
        Comparison::Gt => ordering.is_gt(),
        Comparison::Ge => ordering.is_ge(),
    })
}

/// The expression's truth for `episode`: `Some(true)` selects it.
pub(super) fn evaluate(expr: &Expr, episode: &EpisodeRecord) -> Option<bool> {
    match expr {
        // Kleene's logic: false and unknown is false, true or unknown is true.
        Expr::And(a, b) => match (evaluate(a, episode), evaluate(b, episode)) {
            (Some(false), _) | (_, Some(false)) => Some(false),
            (Some(true), Some(true)) => Some(true),
            _ => None,
        },
        Expr::Or(a, b) => match (evaluate(a, episode), evaluate(b, episode)) {
            (Some(true), _) | (_, Some(true)) => Some(true),
            (Some(false), Some(false)) => Some(false),
            _ => None,
        },
        Expr::Not(a) => evaluate(a, episode).map(|b| !b),
        Expr::Truthy(column) => match value(*column, episode) {
            Value::Bool(b) => Some(b),
            _ => None,
        },
        Expr::Compare(column, op, literal) => compare(&value(*column, episode), *op, literal),
        Expr::In {
            column,
            values,
            negated,
        } => {
            let v = value(*column, episode);
            // `x in (a, b)` is `x = a or x = b`, with the same unknowns.
            let mut found = Some(false);
            for literal in values {
                match compare(&v, Comparison::Eq, literal) {
                    Some(true) => {
                        found = Some(true);
                        break;
                    }
                    None => found = None,
                    Some(false) => {}
                }
            }
            found.map(|f| f != *negated)
        }
        Expr::IsNull { column, negated } => Some(matches!(value(*column, episode), Value::Null) != *negated),
        Expr::Contains {
            column,
            value: name,
            negated,
        } => contains(*column, episode, name).map(|c| c != *negated),
    }
}

/// Whether the list column holds `name`, without collecting it (`None`: not a list column).
fn contains(column: Column, e: &EpisodeRecord, name: &str) -> Option<bool> {
    Some(match column {
        Column::JointNames => e.joint_names.iter().any(|n| n == name),
        Column::ForceSensors => e.force_sensors.iter().any(|n| n == name),
        Column::MediaStreams => e.media_streams.iter().any(|s| s.as_str() == name),
        Column::Tags => e.tags.iter().any(|t| t == name),
        _ => return None,
    })
}
