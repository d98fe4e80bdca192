//! Photos in an S3-compatible bucket (moto's S3 server on 127.0.0.1, installed by
//! `scripts/bootstrap --test` into .deps/moto): the bucket keeps what the local folder keeps
//! (one contract, run on both); a second machine reads a photo another stored, checked
//! against its hash; the sweep leaves a photo another machine has just stored alone; and a
//! survey through the real binary with `blobs.url` leaves no photo in its data directory,
//! and another machine with the same database draws its pictures from the same bucket.

use std::collections::HashSet;
use std::time::Duration;

use trestle::store::blobs::{self, Blob, BlobStore, Bucket};

use crate::common::*;

async fn spooled(store: &dyn BlobStore, bytes: &[u8]) -> String {
    let mut temp = store.begin().await.unwrap();
    temp.write(bytes).await.unwrap();
    let written = temp.finish().await.unwrap();
    store.persist(&written).await.unwrap();
    written.sha256.clone()
}

async fn bytes_of(store: &dyn BlobStore, blob: Blob<'_>) -> Option<Vec<u8>> {
    Some(store.read(blob).await.unwrap()?.bytes().await.unwrap())
}

/// What every blob store keeps, and how it lets go of it.
async fn keeps_blobs(store: &dyn BlobStore) {
    let photo: Vec<u8> = (0..300_000u32).map(|i| (i * 7 % 251) as u8).collect();
    let sha = spooled(store, &photo).await;
    assert_eq!(sha, sha256_hex(&photo));
    // The same bytes again: nothing new, nothing lost.
    assert_eq!(spooled(store, &photo).await, sha);
    assert!(store.exists(Blob::Photo(&sha)).await.unwrap());
    assert_eq!(bytes_of(store, Blob::Photo(&sha)).await.unwrap(), photo);
    let file = store.local_file(Blob::Photo(&sha)).await.unwrap();
    assert_eq!(std::fs::read(file.path()).unwrap(), photo);
    let absent = "0".repeat(64);
    assert!(bytes_of(store, Blob::Photo(&absent)).await.is_none());
    assert_eq!(
        store
            .local_file(Blob::Photo(&absent))
            .await
            .unwrap_err()
            .kind(),
        std::io::ErrorKind::NotFound
    );

    store
        .put(Blob::Thumbnail(&sha), b"thumb".to_vec())
        .await
        .unwrap();
    for id in [7, 8, 9] {
        store
            .put(Blob::Features(id), vec![id as u8; 10])
            .await
            .unwrap();
    }
    // Put again: the new bytes replace the old.
    store
        .put(Blob::Features(7), b"again".to_vec())
        .await
        .unwrap();
    assert_eq!(bytes_of(store, Blob::Features(7)).await.unwrap(), b"again");
    assert_eq!(
        bytes_of(store, Blob::Thumbnail(&sha)).await.unwrap(),
        b"thumb"
    );
    store.remove(Blob::Features(7)).await.unwrap();
    store.remove(Blob::Features(7)).await.unwrap();
    assert!(!store.exists(Blob::Features(7)).await.unwrap());
    assert_eq!(store.sweep_features(&HashSet::from([8])).await.unwrap(), 1);
    assert!(store.exists(Blob::Features(8)).await.unwrap());
    assert!(!store.exists(Blob::Features(9)).await.unwrap());

    let keys: Vec<String> = (0..3).map(|n| format!("{n}{}", "a".repeat(63))).collect();
    for key in &keys {
        let picture = Blob::Picture {
            key,
            extension: "png",
        };
        store.put(picture, vec![1u8; 100]).await.unwrap();
    }
    assert_eq!(store.trim_pictures(150).await.unwrap(), 2);
    let mut left = 0;
    for key in &keys {
        let picture = Blob::Picture {
            key,
            extension: "png",
        };
        left += usize::from(store.exists(picture).await.unwrap());
    }
    assert_eq!(left, 1);

    // An unnamed photo younger than the grace stays (its rows may be about to commit); a
    // named one stays; past the grace an unnamed one goes, with its thumbnail.
    let _gc = store.gc_guard().await;
    let hour = Duration::from_secs(3600);
    assert_eq!(
        store
            .sweep(&HashSet::new(), hour)
            .await
            .unwrap()
            .orphan_blobs,
        0
    );
    let named = HashSet::from([sha.clone()]);
    assert_eq!(
        store
            .sweep(&named, Duration::ZERO)
            .await
            .unwrap()
            .orphan_blobs,
        0
    );
    assert!(store.exists(Blob::Photo(&sha)).await.unwrap());
    assert_eq!(
        store
            .sweep(&HashSet::new(), Duration::ZERO)
            .await
            .unwrap()
            .orphan_blobs,
        1
    );
    assert!(!store.exists(Blob::Photo(&sha)).await.unwrap());
    assert!(!store.exists(Blob::Thumbnail(&sha)).await.unwrap());
}

#[tokio::test]
async fn the_local_folder_keeps_blobs() {
    let dir = tempfile::tempdir().unwrap();
    let store = blobs::open(None, dir.path(), 1 << 30).await.unwrap();
    keeps_blobs(store.as_ref()).await;
}

#[tokio::test]
async fn a_bucket_keeps_blobs_and_machines_share_it() {
    let Some(s3) = S3Server::start() else { return };
    let url = s3.bucket("inspections", "trestle/test").await;
    let keys = Some(("trestle-test", "trestle-test-secret"));
    let one = tempfile::tempdir().unwrap();
    let store = Bucket::open_with_keys(&url, one.path(), 1 << 30, keys)
        .await
        .unwrap();
    keeps_blobs(&store).await;
    assert!(
        files_under(one.path())
            .iter()
            .all(|p| !p.starts_with(one.path().join("blobs/sha256"))),
        "no photo in the data directory"
    );

    // Machine one stores a photo; machine two reads it as a file, fetched into its cache.
    let photo: Vec<u8> = (0..100_000u32).map(|i| (i % 253) as u8).collect();
    let sha = spooled(&store, &photo).await;
    assert!(s3
        .keys("inspections", "trestle/test/photos/")
        .await
        .iter()
        .any(|k| k.ends_with(&sha)));
    let two = tempfile::tempdir().unwrap();
    let other = Bucket::open_with_keys(&url, two.path(), 1 << 30, keys)
        .await
        .unwrap();
    let file = other.local_file(Blob::Photo(&sha)).await.unwrap();
    assert!(file.path().starts_with(two.path()));
    assert_eq!(std::fs::read(file.path()).unwrap(), photo);
    // A fresh photo of machine one, unnamed yet, survives machine two's sweep.
    let _gc = other.gc_guard().await;
    other
        .sweep(&HashSet::new(), Duration::from_secs(3600))
        .await
        .unwrap();
    assert!(store.exists(Blob::Photo(&sha)).await.unwrap());
    // A download in progress on machine two (a task fetching a photo as the sweep runs; it
    // is spooled among the local folder's temp files) survives the sweep; one left older than
    // the grace, by a process that died, goes.
    let downloading = two.path().join("blobs/tmp/download-in-progress.part");
    std::fs::write(&downloading, &photo[..1000]).unwrap();
    let file = other.local_file(Blob::Photo(&sha)).await.unwrap();
    let named = HashSet::from([sha.clone()]);
    other
        .sweep(&named, Duration::from_secs(3600))
        .await
        .unwrap();
    assert!(downloading.exists(), "a download in progress was swept");
    assert!(file.path().exists(), "a cached photo a row names stays");
    other.sweep(&named, Duration::ZERO).await.unwrap();
    assert!(!downloading.exists(), "a cut-off download stays");
    drop(_gc);
    // A cache over its size is trimmed, but not of a photo just handed to a task, which opens
    // it next.
    let small_dir = tempfile::tempdir().unwrap();
    let small = Bucket::open_with_keys(&url, small_dir.path(), 1, keys)
        .await
        .unwrap();
    let in_use = small.local_file(Blob::Photo(&sha)).await.unwrap();
    let _gc = small.gc_guard().await;
    small
        .sweep(&named, Duration::from_secs(3600))
        .await
        .unwrap();
    assert!(in_use.path().exists(), "a photo in use was trimmed");
    let two_minutes_ago = std::time::SystemTime::now() - Duration::from_secs(120);
    std::fs::File::options()
        .write(true)
        .open(in_use.path())
        .unwrap()
        .set_modified(two_minutes_ago)
        .unwrap();
    small
        .sweep(&named, Duration::from_secs(3600))
        .await
        .unwrap();
    assert!(!in_use.path().exists(), "the cache kept past its size");
    drop(_gc);

    // Damaged in the bucket: a third machine refuses it and caches nothing.
    let key = format!("trestle/test/photos/{}/{}/{sha}", &sha[..2], &sha[2..4]);
    s3.put("inspections", &key, b"not the photo".to_vec()).await;
    let three = tempfile::tempdir().unwrap();
    let third = Bucket::open_with_keys(&url, three.path(), 1 << 30, keys)
        .await
        .unwrap();
    let refused = third.local_file(Blob::Photo(&sha)).await.unwrap_err();
    assert_eq!(refused.kind(), std::io::ErrorKind::InvalidData, "{refused}");
    assert!(files_under(&three.path().join("cache")).is_empty());

    // A bucket that is not there stops the start, named.
    let missing = url.replace("s3://inspections/", "s3://no-such-bucket/");
    let err = Bucket::open_with_keys(&missing, three.path(), 1 << 30, keys)
        .await
        .err()
        .unwrap();
    assert!(err.to_string().contains("no-such-bucket"), "{err}");
}

#[tokio::test]
async fn a_survey_through_the_service_keeps_its_photos_in_the_bucket() {
    let Some(s3) = S3Server::start() else { return };
    let url = s3.bucket("bridges", "").await;
    let mut env: Vec<(&str, &str)> = S3_ENV.to_vec();
    env.extend([
        ("TRESTLE_BLOBS__URL", url.as_str()),
        ("TRESTLE_QUEUE__WORKERS", "2"),
    ]);
    let sim = simulated_flight(4, 3).await;
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path(), &env);
    let asset = import_survey(&server, sim.path()).await;
    wait_all_finished(&server).await;
    let chains = server.get_json(&format!("/v1/assets/{asset}/chains")).await;
    assert!(chains["total"].as_i64().unwrap() > 0, "{chains}");
    let images = server.get_json("/v1/surveys/1/images").await;
    let image = &images["items"][0];
    let original = std::fs::read(
        sim.path()
            .join("photos")
            .join(image["file_name"].as_str().unwrap()),
    )
    .unwrap();
    let id = image["id"].as_i64().unwrap();
    let got = client()
        .get(server.url(&format!("/v1/images/{id}/file")))
        .bearer_auth(&server.key)
        .send()
        .await
        .unwrap();
    assert_eq!(got.status().as_u16(), 200);
    assert_eq!(got.bytes().await.unwrap().as_ref(), original.as_slice());
    for dir_in_bucket in ["photos/", "thumbnails/", "features/"] {
        assert!(
            !s3.keys("bridges", dir_in_bucket).await.is_empty(),
            "{dir_in_bucket}"
        );
    }
    let local = files_under(dir.path());
    for kept_elsewhere in ["blobs/sha256", "thumbnails", "features"] {
        assert!(
            !local
                .iter()
                .any(|p| p.starts_with(dir.path().join(kept_elsewhere))),
            "{kept_elsewhere} in the data directory: {local:?}"
        );
    }
    let store_url = server.store_url.clone();
    drop(server);

    // Another machine with the same database (copied here, or the same PostgreSQL database)
    // and the same bucket draws the photo's overlay: its decoder reads the photo fetched from
    // the bucket.
    let elsewhere = tempfile::tempdir().unwrap();
    for name in ["trestle.db", "trestle.db-wal", "admin.key"] {
        if dir.path().join(name).exists() {
            std::fs::copy(dir.path().join(name), elsewhere.path().join(name)).unwrap();
        }
    }
    let mut env = env.clone();
    if let Some(url) = &store_url {
        env.push(("TRESTLE_STORE__URL", url));
    }
    let server = Server::start(elsewhere.path(), &env);
    let overlay = client()
        .get(server.url(&format!("/v1/images/{id}/overlay.png")))
        .bearer_auth(&server.key)
        .send()
        .await
        .unwrap();
    assert_eq!(overlay.status().as_u16(), 200, "{}", server.log_tail());
    assert!(!s3.keys("bridges", "renders/").await.is_empty());
    assert_eq!(files_under(&elsewhere.path().join("cache/photos")).len(), 1);
}
