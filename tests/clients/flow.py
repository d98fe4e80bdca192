"""The README's curl flow through a Python client generated from openapi/openapi.json:
create an asset and a survey, upload photos, wait for the work, read the chains, export.
Run by tests/integration/generated_client.rs: flow.py CLIENT_DIR BASE_URL KEY PHOTO..."""

import io
import json
import sys
import time
from datetime import date
from pathlib import Path

sys.path.insert(0, sys.argv[1])
base, key, photos = sys.argv[2], sys.argv[3], sys.argv[4:]

from trestle_client import AuthenticatedClient  # noqa: E402
from trestle_client.api.assets import asset_progress, create_asset  # noqa: E402
from trestle_client.api.chains import export_asset, list_chains  # noqa: E402
from trestle_client.api.images import get_image_file, list_images, upload_images  # noqa: E402
from trestle_client.api.surveys import create_survey  # noqa: E402
from trestle_client.models import CreateAsset, CreateSurvey, Source, UploadForm  # noqa: E402
from trestle_client.types import File  # noqa: E402

client = AuthenticatedClient(base_url=base, token=key, raise_on_unexpected_status=True)
out = {}

asset = create_asset.sync(client=client, body=CreateAsset(name="Bridge 17", description="north pier"))
out["asset"] = asset.id
survey = create_survey.sync(
    asset.id,
    client=client,
    body=CreateSurvey(name="2026 flight", captured_on=date(2026, 5, 1), source=Source.UAV),
)
out["survey"] = survey.id
files = [
    File(payload=io.BytesIO(Path(p).read_bytes()), file_name=Path(p).name, mime_type="image/jpeg")
    for p in photos
]
uploaded = upload_images.sync(survey.id, client=client, body=UploadForm(file=files))
out["uploaded"] = [f.image_id for f in uploaded.files]

deadline = time.time() + 240
while True:
    progress = asset_progress.sync(asset.id, client=client)
    if progress.chains_up_to_date and progress.matched + progress.failed >= len(photos):
        break
    if time.time() > deadline:
        raise SystemExit(f"the work did not finish: {progress.to_dict()}")
    time.sleep(0.5)
out["matched"] = progress.matched

images = list_images.sync(survey.id, client=client)
out["images"] = images.total
original = get_image_file.sync_detailed(out["uploaded"][0], client=client)
out["file_bytes"] = len(original.content)
out["file_matches"] = original.content == Path(photos[0]).read_bytes()
chains = list_chains.sync(asset.id, client=client)
out["chains"] = chains.total
export = export_asset.sync(asset.id, client=client)
out["exported_images"] = len(export.images)
print(json.dumps(out))
