#!/usr/bin/env bash
# Builds the image preco:local (override with PRECO_IMAGE) with no registry:
# the release binary and what it needs at run time, staged into a root
# filesystem and copied onto `FROM scratch`.
#
#   deploy/docker/build.sh            # cargo build --release -p preco, then the image
#   PRECO_SKIP_CARGO=1 deploy/docker/build.sh   # reuse target/release/preco
#   PRECO_FEATURES=cuda PRECO_IMAGE=preco:cuda deploy/docker/build.sh
#
# It runs on any Linux host with cargo, ldd, strip and docker (or podman via
# DOCKER=podman); nothing is downloaded beyond cargo's crates.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
root="$(cd "$here/../.." && pwd)"
image="${PRECO_IMAGE:-preco:local}"
docker="${DOCKER:-docker}"
cd "$root"

if [[ -z "${PRECO_SKIP_CARGO:-}" ]]; then
    features=()
    [[ -n "${PRECO_FEATURES:-}" ]] && features=(--features "$PRECO_FEATURES")
    cargo build --release --locked -p preco "${features[@]}"
fi
bin="$root/target/release/preco"
[[ -x "$bin" ]] || { echo "build.sh: $bin is missing" >&2; exit 1; }

stage="$here/rootfs"
owned="$here/owned"
rm -rf "$stage" "$owned"
mkdir -p "$stage/usr/local/bin" "$stage/etc/ssl/certs" "$stage/tmp" "$owned/data" "$owned/etc/preco"
chmod 1777 "$stage/tmp"
chmod 0750 "$owned/data" "$owned/etc/preco"
# The binary without its debug info (the release profile keeps line tables
# for profiling; an image does not need them).
strip --strip-debug -o "$stage/usr/local/bin/preco" "$bin"

# Every shared library the binary loads, at the path the loader looks for
# it, and the loader itself.
while read -r lib; do
    [[ -n "$lib" && -e "$lib" ]] || continue
    mkdir -p "$stage$(dirname "$lib")"
    cp -L "$lib" "$stage$lib"
done < <(ldd "$bin" | awk '/=>/ { print $3 } !/=>/ && $1 ~ /^\// { print $1 }')

# Name lookup (glibc ≥ 2.34 has the files and dns modules built in) and
# CA certificates for TLS to anything outside the cluster.
printf 'hosts: files dns\nnetworks: files\n' > "$stage/etc/nsswitch.conf"
for ca in /etc/ssl/certs/ca-certificates.crt /etc/pki/tls/certs/ca-bundle.crt; do
    if [[ -f "$ca" ]]; then cp -L "$ca" "$stage/etc/ssl/certs/ca-certificates.crt"; break; fi
done
printf 'root:x:0:0:root:/root:/sbin/nologin\npreco:x:10001:10001:preco:/tmp:/sbin/nologin\n' > "$stage/etc/passwd"
printf 'root:x:0:\npreco:x:10001:\n' > "$stage/etc/group"

"$docker" build --quiet -t "$image" "$here" >/dev/null
rm -rf "$stage" "$owned"
size=$("$docker" image inspect "$image" --format '{{.Size}}')
echo "built $image: $((size / 1000000)) MB"
