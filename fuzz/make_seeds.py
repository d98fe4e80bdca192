#!/usr/bin/env python3
"""Writes the hand-made seed inputs of the fuzz targets into corpus/<target>/seed-*.

Run once with Pillow installed (python3 fuzz/make_seeds.py); cargo fuzz grows the corpus from
these, and the minimised corpus is committed beside them.
"""
import io
import json
import os
import struct

from PIL import Image

HERE = os.path.dirname(os.path.abspath(__file__))
BOUNDARY = "trestlefuzz"  # checks.rs: BOUNDARY


def write(target, name, data):
    d = os.path.join(HERE, "corpus", target)
    os.makedirs(d, exist_ok=True)
    with open(os.path.join(d, "seed-" + name), "wb") as f:
        f.write(data if isinstance(data, bytes) else data.encode())


def rle_counts(counts):
    """COCO's compressed counts string (pycocotools rleToString)."""
    out = []
    for i, x in enumerate(counts):
        if i > 2:
            x -= counts[i - 2]
        more = True
        while more:
            c = x & 0x1F
            x >>= 5
            more = (x != -1) if (c & 0x10) else (x != 0)
            if more:
                c |= 0x20
            out.append(chr(c + 48))
    return "".join(out)


def jpeg(w, h, exif=None):
    img = Image.new("RGB", (w, h))
    img.putdata([((x * 4) % 256, (y * 5) % 256, 90) for y in range(h) for x in range(w)])
    buf = io.BytesIO()
    if exif is None:
        img.save(buf, "JPEG", quality=80)
    else:
        img.save(buf, "JPEG", quality=80, exif=exif)
    return buf.getvalue()


def with_xmp(jpg, xmp):
    payload = b"http://ns.adobe.com/xap/1.0/\x00" + xmp.encode()
    seg = b"\xff\xe1" + struct.pack(">H", len(payload) + 2) + payload
    return jpg[:2] + seg + jpg[2:]


def multipart(files):
    body = b""
    for name, data in files:
        body += (
            f"--{BOUNDARY}\r\nContent-Disposition: form-data; name=\"file\"; "
            f"filename=\"{name}\"\r\nContent-Type: image/jpeg\r\n\r\n"
        ).encode() + data + b"\r\n"
    return body + f"--{BOUNDARY}--\r\n".encode()


# coco_rle: [height, width] then the counts string
write("coco_rle", "4x4-square", bytes([4, 4]) + rle_counts([5, 2, 2, 2, 5]).encode())
write("coco_rle", "empty", bytes([3, 5]) + rle_counts([15]).encode())
write("coco_rle", "full", bytes([2, 7]) + rle_counts([0, 14]).encode())
write("coco_rle", "stripes", bytes([8, 6]) + rle_counts([1, 3, 4, 2, 6, 8, 9, 15]).encode())

# exif: photos with EXIF (time, GPS, camera, orientation) and DJI XMP
exif = Image.Exif()
exif[0x010F] = "DJI"  # Make
exif[0x0110] = "FC6310"  # Model
exif[0x0112] = 6  # Orientation
exif[0x0132] = "2026:05:01 10:11:12"
gps = {1: "N", 2: (47.0, 22.0, 12.5), 3: "E", 4: (8.0, 33.0, 1.25), 5: b"\x00", 6: 431.5}
exif[0x8825] = gps
ifd = exif.get_ifd(0x8769)
ifd[0x9003] = "2026:05:01 10:11:12"  # DateTimeOriginal
ifd[0x9011] = "+02:00"  # OffsetTimeOriginal
jpg = jpeg(16, 12, exif.tobytes())
write("exif", "exif-gps", jpg)
xmp = ('<x:xmpmeta><rdf:Description drone-dji:GimbalYawDegree="+12.30" '
       'drone-dji:GimbalPitchDegree="-90.00" drone-dji:GimbalRollDegree="+0.00"/></x:xmpmeta>')
write("exif", "exif-gps-xmp", with_xmp(jpg, xmp))
write("exif", "plain", jpeg(8, 8))

# upload: multipart bodies
photo = jpeg(64, 48)
write("upload", "one-photo", multipart([("a.jpg", photo)]))
write("upload", "two-photos", multipart([("a.jpg", photo), ("b.jpg", jpeg(32, 32))]))
write("upload", "path-name", multipart([("../../etc/passwd.jpg", photo)]))
write("upload", "empty", f"--{BOUNDARY}--\r\n")

# coco_import: COCO files for the photo a.jpg (64x48) of the external survey
mask = [0] * (64 * 48)
for x in range(10, 30):
    for y in range(20, 23):
        mask[x * 48 + y] = 1  # column-major, as COCO
runs, cur, n = [], 0, 0
for v in mask:
    if v != cur:
        runs.append(n)
        cur, n = v, 0
    n += 1
runs.append(n)
coco = {
    "images": [{"id": 1, "file_name": "a.jpg", "width": 64, "height": 48}],
    "categories": [{"id": 1, "name": "crack"}, {"id": 2, "name": "ruler"}],
    "annotations": [
        {"id": 7, "image_id": 1, "category_id": 1, "bbox": [10, 20, 20, 3], "area": 60,
         "segmentation": {"size": [48, 64], "counts": rle_counts(runs)}, "defect_id": 1},
        {"id": 8, "image_id": 1, "category_id": 2, "bbox": [40, 5, 10, 30], "area": 300,
         "segmentation": [[40, 5, 50, 5, 50, 35, 40, 35]], "score": 0.9},
    ],
}
write("coco_import", "rle-and-polygon", json.dumps(coco))
# Uncompressed RLE, as CVAT writes masks (iscrowd 1, `images/` prefix): valid; runs one pixel
# short of the photo (422 invalid_mask); a negative run (400); iscrowd 2 (400).
cvat = json.loads(json.dumps(coco))
cvat["images"][0]["file_name"] = "images/a.jpg"
cvat["annotations"] = [{"id": 9, "image_id": 1, "category_id": 1, "bbox": [10, 20, 20, 3],
                        "area": 60, "iscrowd": 1, "segmentation": {"size": [48, 64], "counts": runs}}]
write("coco_import", "uncompressed-rle", json.dumps(cvat))
short = json.loads(json.dumps(cvat))
short["annotations"][0]["segmentation"]["counts"] = runs[:-1] + [runs[-1] - 1]
write("coco_import", "uncompressed-rle-short", json.dumps(short))
negative = json.loads(json.dumps(cvat))
negative["annotations"][0]["segmentation"]["counts"] = [runs[0], -5] + runs[2:]
write("coco_import", "uncompressed-rle-negative", json.dumps(negative))
crowd = json.loads(json.dumps(cvat))
crowd["annotations"][0]["iscrowd"] = 2
write("coco_import", "iscrowd-two", json.dumps(crowd))
coco["annotations"] = []
write("coco_import", "no-annotations", json.dumps(coco))
