-- The CNN descriptors of the photo's four windows (vision::descriptor::REGIONS), one after the
-- other, each as long as `cnn`; NULL where they were not computed (`matching.cnn_regions` off, or
-- a photo indexed before them), and S_CNN then compares the whole photos only.
ALTER TABLE image_index ADD COLUMN cnn_regions BLOB;
