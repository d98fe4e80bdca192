//! The kinds of task the service's queue runs, each with its place in the queue.

/// A kind of task. Each has exactly one handler (`src/jobs/<kind>.rs`) and is stored by its
/// name (`tasks.kind`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum TaskKind {
    /// Checks a stored photo, reads its EXIF and makes its thumbnail.
    Ingest,
    /// Runs the detection models on a photo of a `detection: model` survey.
    Detect,
    /// Extracts a photo's features and its retrieval descriptors.
    Index,
    /// Matches a photo with the asset's other photos that retrieval chooses.
    Match,
    /// Matches given pairs: those the overlap graph's closure asks for.
    MatchPairs,
    /// Joins an asset's defect matches into chains.
    Chains,
    /// Plans the pairs of an asset still to match: the closure of its overlap graph.
    CloseGraph,
    /// Deletes what a deleted asset, survey or photo left behind.
    Purge,
    /// Delivers one event to one webhook.
    Deliver,
}

impl TaskKind {
    /// Every kind, in the order the API lists them.
    pub const ALL: [TaskKind; 9] = [
        TaskKind::Ingest,
        TaskKind::Detect,
        TaskKind::Index,
        TaskKind::Match,
        TaskKind::MatchPairs,
        TaskKind::Chains,
        TaskKind::CloseGraph,
        TaskKind::Purge,
        TaskKind::Deliver,
    ];

    /// The name it is stored and reported by.
    pub const fn as_str(self) -> &'static str {
        match self {
            TaskKind::Ingest => "ingest",
            TaskKind::Detect => "detect",
            TaskKind::Index => "index",
            TaskKind::Match => "match",
            TaskKind::MatchPairs => "match_pairs",
            TaskKind::Chains => "chains",
            TaskKind::CloseGraph => "close_graph",
            TaskKind::Purge => "purge",
            TaskKind::Deliver => "deliver",
        }
    }

    /// Higher runs first: deletions free storage before anything else, a new upload is
    /// checked before older photos are worked on, webhooks hear of changes without waiting
    /// behind the work, and a photo goes through detection and the
    /// index before matching, which comes before the pairs the closure asks for, the chains and
    /// the plan of what is still to match.
    pub fn priority(self) -> i64 {
        match self {
            TaskKind::Purge => 20,
            TaskKind::Deliver => 9,
            TaskKind::Ingest => 10,
            TaskKind::Detect | TaskKind::Index => 8,
            TaskKind::Match => 5,
            TaskKind::MatchPairs => 4,
            TaskKind::Chains | TaskKind::CloseGraph => 0,
        }
    }
}
