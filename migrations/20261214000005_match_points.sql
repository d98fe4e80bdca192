-- Where the matched keypoints are, for drawing: a pair's inliers (image_a -> image_b) and the
-- keypoint matches that voted for a defect match (detection_a -> detection_b). Each is packed
-- little-endian f32 quadruples (xa, ya, xb, yb) in pixels of the EXIF-oriented photos.
ALTER TABLE overlaps ADD COLUMN points BLOB;
ALTER TABLE defect_matches ADD COLUMN points BLOB;
