/// Errors of the transform stages, naming the field and what was expected.
#[derive(Debug, thiserror::Error)]
pub enum TransformError {
    #[error("invalid {field}: expected {expected}, got {got}")]
    InvalidInput {
        field: &'static str,
        expected: String,
        got: String,
    },

    #[error("{field}: timestamps must increase, but sample {index} at {time_s} s follows {previous_s} s")]
    NonMonotonic {
        field: &'static str,
        index: usize,
        time_s: f64,
        previous_s: f64,
    },
}

pub type Result<T, E = TransformError> = std::result::Result<T, E>;
