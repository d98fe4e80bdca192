//! `match_pairs`: matches a photo with given partners only, the pairs the overlap graph's
//! closure asks for (see `chains.rs`), and whether this is their last try under the quiet
//! asset's placement.

use async_trait::async_trait;

use super::match_photo::{match_photo, Partners};
use super::{TaskContext, TaskError, TaskHandler, TaskKind};
use crate::store::tasks::Task;

#[derive(serde::Deserialize)]
struct PairsPayload {
    pairs: Vec<i64>,
    #[serde(default)]
    last: bool,
}

pub struct MatchPairs;

#[async_trait]
impl TaskHandler for MatchPairs {
    fn kind(&self) -> TaskKind {
        TaskKind::MatchPairs
    }

    async fn run(&self, ctx: &TaskContext, task: &Task) -> Result<(), TaskError> {
        let payload: PairsPayload = serde_json::from_str(&task.payload)
            .map_err(|e| TaskError::Input(format!("bad payload: {e}")))?;
        match_photo(ctx, task, Partners::Given(payload.pairs, payload.last)).await
    }
}
