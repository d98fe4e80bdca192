-- The photo's CNN global descriptor (little-endian f32, unit length) for S_CNN; NULL when no
-- descriptor model is loaded. Like `words`, it is the truth the retrieval index is built from.
ALTER TABLE image_index ADD COLUMN cnn BLOB;
