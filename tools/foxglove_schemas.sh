#!/usr/bin/env bash
# Foxglove's published JSON Schemas (@foxglove/schemas on npm), written as one JSON object keyed
# by schema name ("foxglove.LocationFix", ...) for the tests that validate rfidnav's Foxglove
# messages against them. Fetched by `make test`, never committed: they are Foxglove's, not ours.
set -euo pipefail
version=${1:?version}
out=${2:?output file}
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
(cd "$work" && npm pack --silent "@foxglove/schemas@$version" >/dev/null && tar xzf foxglove-schemas-*.tgz)
node -e '
const schemas = require(process.argv[1]);
const byName = {};
for (const value of Object.values(schemas)) if (value && value.title) byName[value.title] = value;
require("fs").writeFileSync(process.argv[2], JSON.stringify(byName));
' "$work/package/jsonschema.js" "$out.tmp"
mv "$out.tmp" "$out"
