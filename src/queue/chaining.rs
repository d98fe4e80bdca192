//! `chains`: joins an asset's defect matches into chains (one physical defect each), keeping
//! chain ids stable. Runs one at a time per asset.

use std::collections::HashMap;

use async_trait::async_trait;

use super::{TaskContext, TaskError, TaskHandler, CHAINS};
use crate::chains::{components, keep_ids};
use crate::store::tasks::Task;
use crate::store::{chains, detections, matches};

pub struct Chains;

#[async_trait]
impl TaskHandler for Chains {
    fn kind(&self) -> &'static str {
        CHAINS
    }

    async fn run(&self, ctx: &TaskContext, task: &Task) -> Result<(), TaskError> {
        let asset_id = task
            .asset_id
            .ok_or_else(|| TaskError::Input("chains task without an asset".into()))?;
        let mut tx = ctx.begin().await?;
        let edges: Vec<(i64, i64)> = matches::defect_matches(&mut *tx, asset_id)
            .await?
            .into_iter()
            .map(|m| (m.detection_a, m.detection_b))
            .collect();
        let class: HashMap<i64, String> = detections::for_asset(&mut *tx, asset_id)
            .await?
            .into_iter()
            .map(|d| (d.id, d.class))
            .collect();
        let groups = components(&edges);
        let previous = chains::memberships(&mut *tx, asset_id).await?;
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
        chains::replace_all(&mut tx, asset_id, &rows).await?;
        ctx.succeed(tx, task).await
    }
}
