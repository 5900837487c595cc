#!/usr/bin/env bash
# Makes a local stand-in for debian:bookworm-slim, for machines that reach Debian's archive but
# no container registry (this project's dev and CI machines). Prints the image name.
#
#   bash docker/mkbase.sh            -> localhost/detarnet-base:bookworm-slim
#   bash docker/mkbase.sh rust       -> localhost/detarnet-rust-standin:bookworm, a stand-in for
#       rust:1.95-bookworm: the base + gcc + the host's CA bundle, with PATH set to
#       /usr/local/rustup/toolchains/host/bin, where the build bind-mounts the host's toolchain
#       (`rustc --print sysroot`; podman build -v SYSROOT:/usr/local/rustup/toolchains/host:ro).
#
# debootstrap (minbase) + the same slimming debian:*-slim gets (no docs, man pages, locales,
# apt lists), plus ca-certificates and curl (curl is what the runtime stage installs for its
# HEALTHCHECK anyway; having it in the base keeps the image build offline).
# Cached: the root-fs tarball under $DETARNET_CACHE/docker/ (default ~/.cache/detarnet/docker/),
# the image in podman's store. A fresh machine pays ~1 min (debootstrap), a rerun ~0 s.
set -euo pipefail
cache=${DETARNET_CACHE:-$HOME/.cache/detarnet}/docker
suite=${DEBIAN_SUITE:-bookworm}
mirror=${DEBIAN_MIRROR:-http://deb.debian.org/debian}
recipe=v1                                   # bump when the recipe below changes
image=${BASE_IMAGE_NAME:-localhost/detarnet-base:$suite-slim}
tarball="$cache/debian-$suite-slim-$recipe.tar"
log() { echo "mkbase: $*" >&2; }
what=${1:-base}

make_rust_standin() {
  local rust_image=localhost/detarnet-rust-standin:$suite dir
  if podman image exists "$rust_image" \
     && [ "$(podman image inspect -f '{{index .Labels "detarnet.base.recipe"}}' "$rust_image")" = "$recipe" ]; then
    log "$rust_image present"; echo "$rust_image"; return
  fi
  dir=$(mktemp -d)
  # The host's CA bundle: where the registries are reached through a TLS-intercepting proxy
  # that the host trusts, the build's pip and cargo trust it too.
  cp /etc/ssl/certs/ca-certificates.crt "$dir/host-ca.crt"
  cat > "$dir/Containerfile" <<'EOF'
ARG BASE
FROM ${BASE}
ARG RECIPE
LABEL detarnet.base.recipe=${RECIPE}
COPY host-ca.crt /etc/ssl/host-ca.crt
ENV SSL_CERT_FILE=/etc/ssl/host-ca.crt PIP_CERT=/etc/ssl/host-ca.crt CARGO_HTTP_CAINFO=/etc/ssl/host-ca.crt \
    CARGO_HOME=/usr/local/cargo \
    PATH=/usr/local/rustup/toolchains/host/bin:/usr/local/cargo/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin
RUN apt-get update && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends gcc libc6-dev \
    && rm -rf /var/lib/apt/lists/* && mkdir -p /usr/local/rustup/toolchains/host /usr/local/cargo
EOF
  podman build --runtime runc --ulimit nofile=1000:1000 --ulimit nproc=1000:1000 --pull=never \
    --build-arg "BASE=$image" --build-arg "RECIPE=$recipe" -t "$rust_image" "$dir" > "$dir/log" 2>&1 \
    || { tail -n 20 "$dir/log" >&2; rm -rf "$dir"; exit 1; }
  rm -rf "$dir"
  log "built $rust_image"
  echo "$rust_image"
}

if podman image exists "$image" \
   && [ "$(podman image inspect -f '{{index .Labels "detarnet.base.recipe"}}' "$image" 2>/dev/null)" = "$recipe" ]; then
  log "$image present"
  if [ "$what" = rust ]; then make_rust_standin; else echo "$image"; fi
  exit 0
fi

if [ ! -s "$tarball" ]; then
  command -v debootstrap >/dev/null || { log "debootstrap missing (apt-get install debootstrap)"; exit 1; }
  mkdir -p "$cache"
  root=$(mktemp -d "$cache/rootfs.XXXXXX")
  trap 'rm -rf "$root"' EXIT
  log "debootstrap $suite (minbase) from $mirror ..."
  debootstrap --variant=minbase --include=ca-certificates,curl "$suite" "$root" "$mirror" \
    > "$cache/debootstrap.log" 2>&1 || { tail -n 20 "$cache/debootstrap.log" >&2; exit 1; }

  # The slimming that debian:*-slim images get (debuerreotype's slimify), and apt settings
  # for containers (no recommends, no caches).
  cat > "$root/etc/dpkg/dpkg.cfg.d/docker-slim" <<'EOF'
path-exclude /usr/share/doc/*
path-include /usr/share/doc/*/copyright
path-exclude /usr/share/man/*
path-exclude /usr/share/groff/*
path-exclude /usr/share/info/*
path-exclude /usr/share/lintian/*
path-exclude /usr/share/linda/*
path-exclude /usr/share/locale/*
EOF
  cat > "$root/etc/apt/apt.conf.d/docker-slim" <<'EOF'
APT::Install-Recommends "false";
APT::Install-Suggests "false";
Acquire::Languages "none";
Dir::Cache::pkgcache "";
Dir::Cache::srcpkgcache "";
EOF
  cat > "$root/etc/apt/sources.list" <<EOF
deb http://deb.debian.org/debian $suite main
deb http://deb.debian.org/debian $suite-updates main
deb http://deb.debian.org/debian-security $suite-security main
EOF
  find "$root/usr/share/doc" -mindepth 1 -not -name copyright -not -type d -delete
  find "$root/usr/share/doc" -mindepth 1 -type d -empty -delete
  rm -rf "$root"/usr/share/{man,groff,info,lintian,linda,locale}/* \
         "$root"/var/cache/apt/archives/*.deb "$root"/var/cache/apt/*.bin \
         "$root"/var/lib/apt/lists/* "$root"/var/log/* "$root"/var/cache/debconf/*-old \
         "$root"/etc/resolv.conf "$root"/etc/hostname "$root"/tmp/*
  : > "$root/etc/hostname"
  tar -C "$root" --numeric-owner --exclude='./dev/*' --exclude='./proc/*' --exclude='./sys/*' \
      -cf "$tarball.part" .
  mv "$tarball.part" "$tarball"
  rm -rf "$root"; trap - EXIT
  log "root fs cached at $tarball ($(du -h "$tarball" | cut -f1))"
fi

podman import --quiet \
  --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
  --change 'CMD ["bash"]' \
  --change "LABEL detarnet.base.recipe=$recipe" \
  "$tarball" "$image" >/dev/null
log "imported $image"
if [ "$what" = rust ]; then make_rust_standin; else echo "$image"; fi
