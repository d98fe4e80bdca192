//! `chains`: joins an asset's defect matches into chains (one physical defect each), keeping
//! chain ids stable. Runs one at a time per asset. What is still to match is `close_graph`'s.

use std::collections::HashMap;

use async_trait::async_trait;

use super::{TaskContext, TaskError, TaskHandler, TaskKind};
use crate::store::tasks::Task;
use crate::store::{chains, detections, matches};
use trestle_core::chains::{components, keep_ids};

pub struct Chains;

#[async_trait]
impl TaskHandler for Chains {
    fn kind(&self) -> TaskKind {
        TaskKind::Chains
    }

    async fn run(&self, ctx: &TaskContext, task: &Task) -> Result<(), TaskError> {
        let asset_id = task
            .asset_id
            .ok_or_else(|| TaskError::Input("chains task without an asset".into()))?;
        // Read in a read transaction (one snapshot, without SQLite's write lock), written in a
        // short one. Only this task writes chains, and it runs one at a time per asset; a match
        // that commits meanwhile enqueues the next chains task, which sees it.
        let mut read = ctx.app.db.read().await?;
        let edges: Vec<(i64, i64)> = matches::defect_matches(&mut read, asset_id)
            .await?
            .into_iter()
            .map(|m| (m.detection_a, m.detection_b))
            .collect();
        let class: HashMap<i64, String> = detections::for_asset(&mut read, asset_id)
            .await?
            .into_iter()
            .map(|d| (d.id, d.class))
            .collect();
        let groups = components(&edges);
        let previous = chains::memberships(&mut read, asset_id).await?;
        let ids = keep_ids(&groups, &previous);
        let rows: Vec<(Option<i64>, String, Vec<i64>)> = groups
            .into_iter()
            .zip(ids)
            .map(|(members, id)| {
                let c = members
                    .first()
                    .and_then(|d| class.get(d))
                    .cloned()
                    .unwrap_or_else(|| "unknown".into());
                (id, c, members)
            })
            .collect();
        read.rollback().await?;
        let mut tx = ctx.begin().await?;
        chains::replace_all(&mut tx, asset_id, &rows).await?;
        ctx.succeed(tx, task).await
    }
}
