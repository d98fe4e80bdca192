-- Detections, features, retrieved and verified photo pairs, defect matches and chains.

CREATE TABLE detections (
    id          INTEGER PRIMARY KEY,
    image_id    INTEGER NOT NULL REFERENCES images(id) ON DELETE CASCADE,
    asset_id    INTEGER NOT NULL,
    class       TEXT    NOT NULL,
    score       REAL,
    bbox_x      INTEGER NOT NULL,
    bbox_y      INTEGER NOT NULL,
    bbox_w      INTEGER NOT NULL,
    bbox_h      INTEGER NOT NULL,
    area        INTEGER NOT NULL,
    -- COCO compressed RLE over the EXIF-oriented photo (mask_height x mask_width)
    rle         TEXT    NOT NULL,
    mask_width  INTEGER NOT NULL,
    mask_height INTEGER NOT NULL,
    source      TEXT    NOT NULL CHECK (source IN ('external', 'model')),
    external_id INTEGER,
    created_at  INTEGER NOT NULL
);
CREATE INDEX detections_image ON detections(image_id);
CREATE INDEX detections_asset ON detections(asset_id, class);

-- One row per photo pair that was matched (image_a < image_b).
CREATE TABLE overlaps (
    image_a    INTEGER NOT NULL REFERENCES images(id) ON DELETE CASCADE,
    image_b    INTEGER NOT NULL REFERENCES images(id) ON DELETE CASCADE,
    asset_id   INTEGER NOT NULL,
    s_sift     REAL,
    s_cnn      REAL,
    s          REAL,
    tentative  INTEGER NOT NULL,
    inliers    INTEGER NOT NULL,
    model      TEXT,
    verified   INTEGER NOT NULL,
    homography TEXT,                 -- JSON 3x3, image_a -> image_b
    created_at INTEGER NOT NULL,
    PRIMARY KEY (image_a, image_b),
    CHECK (image_a < image_b)
);
CREATE INDEX overlaps_asset ON overlaps(asset_id);
CREATE INDEX overlaps_b ON overlaps(image_b);

CREATE TABLE defect_matches (
    detection_a INTEGER NOT NULL REFERENCES detections(id) ON DELETE CASCADE,
    detection_b INTEGER NOT NULL REFERENCES detections(id) ON DELETE CASCADE,
    image_a     INTEGER NOT NULL,
    image_b     INTEGER NOT NULL,
    asset_id    INTEGER NOT NULL,
    votes       INTEGER NOT NULL,
    agreement   REAL,
    created_at  INTEGER NOT NULL,
    PRIMARY KEY (detection_a, detection_b)
);
CREATE INDEX defect_matches_asset ON defect_matches(asset_id);
CREATE INDEX defect_matches_images ON defect_matches(image_a, image_b);

CREATE TABLE chains (
    id         INTEGER PRIMARY KEY,
    asset_id   INTEGER NOT NULL REFERENCES assets(id) ON DELETE CASCADE,
    class      TEXT    NOT NULL,
    created_at INTEGER NOT NULL,
    updated_at INTEGER NOT NULL
);
CREATE INDEX chains_asset ON chains(asset_id);

CREATE TABLE chain_members (
    detection_id INTEGER PRIMARY KEY REFERENCES detections(id) ON DELETE CASCADE,
    chain_id     INTEGER NOT NULL REFERENCES chains(id) ON DELETE CASCADE
);
CREATE INDEX chain_members_chain ON chain_members(chain_id);
