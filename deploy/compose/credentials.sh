#!/usr/bin/env bash
# Copies what a client on the host needs (the CA certificate and a user
# token) out of the compose cluster's `pki` volume into DIR.
#   deploy/compose/credentials.sh DIR [docker-compose options...]
set -euo pipefail
dir="${1:?usage: credentials.sh DIR [docker-compose options]}"
shift
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
compose=(docker-compose -f "$here/docker-compose.yml" "$@")
cid="$("${compose[@]}" ps -q coordinator)"
[[ -n "$cid" ]] || { echo "credentials.sh: the coordinator is not running" >&2; exit 1; }
mkdir -p "$dir"
docker cp "$cid:/etc/preco/ca.crt" "$dir/ca.crt"
docker cp "$cid:/etc/preco/user-token" "$dir/user-token"
chmod 600 "$dir/user-token"
echo "$dir: ca.crt and user-token (use --tls-ca $dir/ca.crt --token-file $dir/user-token)"
