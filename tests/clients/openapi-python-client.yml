# openapi-python-client's settings for the generated-client test (tests/integration/generated_client.rs).
project_name_override: trestle-client
package_name_override: trestle_client
post_hooks: []
# Photos, thumbnails and pictures come back as bytes.
content_type_overrides:
  image/*: application/octet-stream
  image/png: application/octet-stream
  image/jpeg: application/octet-stream
