-- What the index holds for each photo: its bag of visual words (pairs of little-endian u32:
-- word, count), from which the inverted file and TF-IDF weights are rebuilt, and a key of the
-- ruler masks its keypoints were filtered with (a change means the features are stale).
CREATE TABLE image_index (
    image_id    INTEGER PRIMARY KEY REFERENCES images(id) ON DELETE CASCADE,
    asset_id    INTEGER NOT NULL,
    words       BLOB,
    utility_key TEXT    NOT NULL
);
CREATE INDEX image_index_asset ON image_index(asset_id);
