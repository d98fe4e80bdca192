-- The event log behind GET /v1/events: every change of a task's status, and surveys and
-- assets created, changed or deleted, written by triggers in the transaction that made the
-- change (so no change is missed and none is told that did not commit). `id` only grows:
-- it is the stream's Last-Event-ID.
CREATE TABLE events (
    id         INTEGER PRIMARY KEY AUTOINCREMENT,
    asset_id   INTEGER,
    kind       TEXT    NOT NULL,
    data       TEXT    NOT NULL,
    created_at INTEGER NOT NULL
);
CREATE INDEX events_asset ON events(asset_id, id);
CREATE INDEX events_created ON events(created_at);

CREATE TRIGGER events_task_enqueued AFTER INSERT ON tasks BEGIN
    INSERT INTO events (asset_id, kind, data, created_at) VALUES (NEW.asset_id, 'task',
        json_object('task_id', NEW.id, 'kind', NEW.kind, 'status', NEW.status,
                    'asset_id', NEW.asset_id, 'survey_id', NEW.survey_id, 'image_id', NEW.image_id,
                    'attempts', NEW.attempts, 'error', NEW.error),
        CAST((julianday('now') - 2440587.5) * 86400000 AS INTEGER));
END;

CREATE TRIGGER events_task_status AFTER UPDATE OF status ON tasks
WHEN NEW.status IS NOT OLD.status BEGIN
    INSERT INTO events (asset_id, kind, data, created_at) VALUES (NEW.asset_id, 'task',
        json_object('task_id', NEW.id, 'kind', NEW.kind, 'status', NEW.status,
                    'asset_id', NEW.asset_id, 'survey_id', NEW.survey_id, 'image_id', NEW.image_id,
                    'attempts', NEW.attempts, 'error', NEW.error),
        CAST((julianday('now') - 2440587.5) * 86400000 AS INTEGER));
END;

-- The asset's work is all done (nothing enqueued or running): its chains are up to date.
-- Follow-up work is queued in the same transaction before a task is marked finished, so this
-- fires only when nothing follows.
CREATE TRIGGER events_asset_quiet AFTER UPDATE OF status ON tasks
WHEN NEW.status IS NOT OLD.status AND NEW.status IN ('succeeded', 'failed', 'canceled')
     AND NEW.asset_id IS NOT NULL
     AND NOT EXISTS (SELECT 1 FROM tasks t WHERE t.asset_id = NEW.asset_id
                                            AND t.status IN ('enqueued', 'processing')) BEGIN
    INSERT INTO events (asset_id, kind, data, created_at) VALUES (NEW.asset_id, 'asset',
        json_object('asset_id', NEW.asset_id, 'change', 'quiet'),
        CAST((julianday('now') - 2440587.5) * 86400000 AS INTEGER));
END;

CREATE TRIGGER events_survey_created AFTER INSERT ON surveys BEGIN
    INSERT INTO events (asset_id, kind, data, created_at) VALUES (NEW.asset_id, 'survey',
        json_object('survey_id', NEW.id, 'asset_id', NEW.asset_id, 'change', 'created'),
        CAST((julianday('now') - 2440587.5) * 86400000 AS INTEGER));
END;

CREATE TRIGGER events_survey_deleted AFTER DELETE ON surveys BEGIN
    INSERT INTO events (asset_id, kind, data, created_at) VALUES (OLD.asset_id, 'survey',
        json_object('survey_id', OLD.id, 'asset_id', OLD.asset_id, 'change', 'deleted'),
        CAST((julianday('now') - 2440587.5) * 86400000 AS INTEGER));
END;

CREATE TRIGGER events_asset_created AFTER INSERT ON assets BEGIN
    INSERT INTO events (asset_id, kind, data, created_at) VALUES (NEW.id, 'asset',
        json_object('asset_id', NEW.id, 'change', 'created'),
        CAST((julianday('now') - 2440587.5) * 86400000 AS INTEGER));
END;

CREATE TRIGGER events_asset_updated AFTER UPDATE ON assets BEGIN
    INSERT INTO events (asset_id, kind, data, created_at) VALUES (NEW.id, 'asset',
        json_object('asset_id', NEW.id, 'change', 'updated'),
        CAST((julianday('now') - 2440587.5) * 86400000 AS INTEGER));
END;

CREATE TRIGGER events_asset_deleted AFTER DELETE ON assets BEGIN
    INSERT INTO events (asset_id, kind, data, created_at) VALUES (OLD.id, 'asset',
        json_object('asset_id', OLD.id, 'change', 'deleted'),
        CAST((julianday('now') - 2440587.5) * 86400000 AS INTEGER));
END;
