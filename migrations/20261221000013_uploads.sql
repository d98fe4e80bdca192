-- Resumable (tus) uploads in progress: one photo each, its bytes in the blob store
-- (`uploads/<id>`) until it is complete and accepted like any uploaded photo.
CREATE TABLE uploads (
    id         TEXT    PRIMARY KEY,
    survey_id  INTEGER NOT NULL REFERENCES surveys(id) ON DELETE CASCADE,
    key_id     INTEGER NOT NULL,
    length     INTEGER NOT NULL,
    file_name  TEXT    NOT NULL,
    created_at INTEGER NOT NULL,
    expires_at INTEGER NOT NULL,
    image_id   INTEGER,
    outcome    TEXT
);
CREATE INDEX uploads_expires ON uploads(expires_at);
