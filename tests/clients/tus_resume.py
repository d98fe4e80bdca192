"""A photo sent with a real tus client (tuspy) over a connection cut mid-file, then resumed.
Run by tests/integration/resumable.rs: tus_resume.py BASE_URL KEY SURVEY_ID PHOTO
Prints the upload's URL and the offsets seen, as JSON."""

import http.client
import json
import sys
import time
from urllib.parse import urlparse

from tusclient import client as tus

base, key, survey, photo = sys.argv[1], sys.argv[2], sys.argv[3], sys.argv[4]
data = open(photo, "rb").read()
endpoint = f"{base}/v1/surveys/{survey}/uploads"
auth = {"Authorization": f"Bearer {key}"}
out = {"length": len(data)}

# A tablet starts the upload in 16 KiB chunks, with checksums, and gets three of them through.
first = tus.TusClient(endpoint, headers=auth).uploader(
    photo, chunk_size=16 * 1024, metadata={"filename": "IMG_0042.jpg"}, upload_checksum=True
)
first.set_url(first.create_url())
first.offset = 0
for _ in range(3):
    first.upload_chunk()
out["url"] = first.url
out["after_chunks"] = first.offset

# Then the link drops in the middle of the next PATCH: 20 000 bytes promised, 7 000 sent.
u = urlparse(first.url)
conn = http.client.HTTPConnection(u.hostname, u.port, timeout=10)
conn.putrequest("PATCH", u.path)
for name, value in [
    ("Authorization", auth["Authorization"]),
    ("Tus-Resumable", "1.0.0"),
    ("Upload-Offset", str(first.offset)),
    ("Content-Type", "application/offset+octet-stream"),
    ("Content-Length", "20000"),
]:
    conn.putheader(name, value)
conn.endheaders()
conn.send(data[first.offset : first.offset + 7000])
conn.sock.close()

# The app restarts, which takes a moment: the server has to see the cut request before it can
# keep its bytes. Until it has (up to 5 s), a HEAD answers the offset before them.
out["probes"] = []
for _ in range(50):
    probe = http.client.HTTPConnection(u.hostname, u.port, timeout=10)
    probe.request("HEAD", u.path, headers={"Authorization": auth["Authorization"], "Tus-Resumable": "1.0.0"})
    answer = probe.getresponse()
    offset = int(answer.getheader("Upload-Offset") or 0)
    out["probes"].append([answer.status, offset])
    probe.close()
    if offset > first.offset:
        break
    time.sleep(0.1)

# Later, a new client (the app restarted) resumes from the server's offset and finishes.
resumed = tus.TusClient(endpoint, headers=auth).uploader(
    photo, chunk_size=16 * 1024, url=first.url, upload_checksum=True
)
out["resumed_at"] = resumed.offset
resumed.upload()
out["final"] = resumed.offset
print(json.dumps(out))
