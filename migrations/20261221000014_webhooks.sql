-- Webhooks: each event of the log (migration 12) that a webhook takes is delivered to it by a
-- `deliver` task of the durable queue, signed with the webhook's secret; every attempt is
-- logged. `cursor` is the last event fanned out to the webhook.
CREATE TABLE webhooks (
    id         INTEGER PRIMARY KEY,
    key_id     INTEGER NOT NULL,
    url        TEXT    NOT NULL,
    secret     TEXT    NOT NULL,
    asset_id   INTEGER,
    kinds      TEXT,
    cursor     INTEGER NOT NULL,
    created_at INTEGER NOT NULL
);

CREATE TABLE webhook_deliveries (
    id          INTEGER PRIMARY KEY,
    webhook_id  INTEGER NOT NULL REFERENCES webhooks(id) ON DELETE CASCADE,
    event_id    INTEGER NOT NULL,
    attempt     INTEGER NOT NULL,
    status      INTEGER,
    error       TEXT,
    duration_ms INTEGER NOT NULL,
    created_at  INTEGER NOT NULL
);
CREATE INDEX webhook_deliveries_hook ON webhook_deliveries(webhook_id, id);

-- A delivery's own task is not an event: the log (and every webhook) would otherwise hear of
-- each delivery, three times.
DROP TRIGGER events_task_enqueued;
DROP TRIGGER events_task_status;

CREATE TRIGGER events_task_enqueued AFTER INSERT ON tasks
WHEN NEW.kind <> 'deliver' BEGIN
    INSERT INTO events (asset_id, kind, data, created_at) VALUES (NEW.asset_id, 'task',
        json_object('task_id', NEW.id, 'kind', NEW.kind, 'status', NEW.status,
                    'asset_id', NEW.asset_id, 'survey_id', NEW.survey_id, 'image_id', NEW.image_id,
                    'attempts', NEW.attempts, 'error', NEW.error),
        CAST((julianday('now') - 2440587.5) * 86400000 AS INTEGER));
END;

CREATE TRIGGER events_task_status AFTER UPDATE OF status ON tasks
WHEN NEW.status IS NOT OLD.status AND NEW.kind <> 'deliver' BEGIN
    INSERT INTO events (asset_id, kind, data, created_at) VALUES (NEW.asset_id, 'task',
        json_object('task_id', NEW.id, 'kind', NEW.kind, 'status', NEW.status,
                    'asset_id', NEW.asset_id, 'survey_id', NEW.survey_id, 'image_id', NEW.image_id,
                    'attempts', NEW.attempts, 'error', NEW.error),
        CAST((julianday('now') - 2440587.5) * 86400000 AS INTEGER));
END;
