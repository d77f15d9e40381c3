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

    #[error("episode {episode}: {field}: expected {expected}, got {got}")]
    EpisodeMismatch {
        episode: String,
        field: &'static str,
        expected: String,
        got: String,
    },

    #[error("{table} has no row for frame {frame} of episode {episode}")]
    MissingRow { table: String, episode: String, frame: u32 },

    #[error("{context}")]
    Arrow {
        context: String,
        #[source]
        source: Box<arrow::error::ArrowError>,
    },

    #[error("a worker task failed")]
    Worker(#[from] tokio::task::JoinError),

    #[error("manifest attachment `{name}` of version {version}")]
    Attachment {
        name: &'static str,
        version: u64,
        #[source]
        source: serde_json::Error,
    },

    /// An error of one episode (and frame), with where it happened.
    #[error("episode {episode}{}", frame.map(|f| format!(" frame {f}")).unwrap_or_default())]
    InEpisode {
        episode: String,
        frame: Option<usize>,
        #[source]
        source: Box<TransformError>,
    },

    #[error(transparent)]
    Store(Box<touchline_store::StoreError>),
}

impl TransformError {
    /// This error, as having happened in `episode` (at `frame`).
    pub fn at(self, episode: &touchline_store::EpisodeId, frame: Option<usize>) -> Self {
        TransformError::InEpisode {
            episode: episode.to_string(),
            frame,
            source: Box::new(self),
        }
    }
}

impl From<touchline_store::StoreError> for TransformError {
    fn from(error: touchline_store::StoreError) -> Self {
        TransformError::Store(Box::new(error))
    }
}

pub type Result<T, E = TransformError> = std::result::Result<T, E>;
