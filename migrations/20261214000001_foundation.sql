-- Times are Unix milliseconds (UTC): they compare and sort as integers.

CREATE TABLE assets (
    id          INTEGER PRIMARY KEY,
    name        TEXT    NOT NULL,
    description TEXT,
    created_at  INTEGER NOT NULL,
    updated_at  INTEGER NOT NULL
);

CREATE TABLE surveys (
    id          INTEGER PRIMARY KEY,
    asset_id    INTEGER NOT NULL REFERENCES assets(id) ON DELETE CASCADE,
    name        TEXT    NOT NULL,
    captured_on TEXT    NOT NULL,            -- YYYY-MM-DD
    source      TEXT    NOT NULL CHECK (source IN ('uav', 'manual')),
    detection   TEXT    NOT NULL CHECK (detection IN ('model', 'external')),
    created_at  INTEGER NOT NULL
);
CREATE INDEX surveys_asset ON surveys(asset_id);

CREATE TABLE images (
    id            INTEGER PRIMARY KEY,
    asset_id      INTEGER NOT NULL REFERENCES assets(id) ON DELETE CASCADE,
    survey_id     INTEGER NOT NULL REFERENCES surveys(id) ON DELETE CASCADE,
    sha256        TEXT    NOT NULL,
    file_name     TEXT    NOT NULL,
    content_type  TEXT    NOT NULL,
    byte_size     INTEGER NOT NULL,
    width         INTEGER NOT NULL,
    height        INTEGER NOT NULL,
    created_at    INTEGER NOT NULL,
    -- EXIF / XMP, filled by the ingest task
    captured_at   TEXT,
    gps_lat       REAL,
    gps_lon       REAL,
    gps_alt       REAL,
    camera_make   TEXT,
    camera_model  TEXT,
    orientation   INTEGER,
    gimbal_yaw    REAL,
    gimbal_pitch  REAL,
    gimbal_roll   REAL,
    -- pipeline state: what is left to do is a query
    ingested_at   INTEGER,
    detected_at   INTEGER,
    indexed_at    INTEGER,
    matched_at    INTEGER,
    failed_at     INTEGER,
    last_error    TEXT
);
CREATE UNIQUE INDEX images_asset_hash ON images(asset_id, sha256);
CREATE INDEX images_survey ON images(survey_id, id);
CREATE INDEX images_sha256 ON images(sha256);

-- Task rows outlive the images and assets they were about: no foreign keys here.
CREATE TABLE tasks (
    id               INTEGER PRIMARY KEY,
    kind             TEXT    NOT NULL,
    status           TEXT    NOT NULL CHECK (status IN ('enqueued', 'processing', 'succeeded', 'failed', 'canceled')),
    priority         INTEGER NOT NULL DEFAULT 0,
    asset_id         INTEGER,
    survey_id        INTEGER,
    image_id         INTEGER,
    payload          TEXT    NOT NULL DEFAULT '{}',
    attempts         INTEGER NOT NULL DEFAULT 0,
    max_attempts     INTEGER NOT NULL,
    run_after        INTEGER NOT NULL,
    lease_owner      TEXT,
    lease_until      INTEGER,
    cancel_requested INTEGER NOT NULL DEFAULT 0,
    error            TEXT,
    enqueued_at      INTEGER NOT NULL,
    started_at       INTEGER,
    finished_at      INTEGER
);
CREATE INDEX tasks_claim ON tasks(status, priority, run_after, id);
CREATE INDEX tasks_asset ON tasks(asset_id, id);
CREATE INDEX tasks_image ON tasks(image_id);

CREATE TABLE api_keys (
    id          INTEGER PRIMARY KEY,
    name        TEXT    NOT NULL,
    prefix      TEXT    NOT NULL,            -- first characters, to recognise a key in lists
    key_hash    TEXT    NOT NULL UNIQUE,     -- SHA-256 of the whole key
    scopes      TEXT    NOT NULL,            -- JSON array
    asset_ids   TEXT,                        -- JSON array, NULL = every asset
    created_at  INTEGER NOT NULL,
    expires_at  INTEGER,
    revoked_at  INTEGER
);
