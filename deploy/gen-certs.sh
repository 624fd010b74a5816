#!/usr/bin/env bash
# Generate a private CA and the TLS certificates for a mutual-TLS edge-emu deployment.
#
#   deploy/gen-certs.sh [-o DIR] [-n DEVICES] [-s SAN] [-d DAYS] [-i INSTALL_DIR] [-f]
#
#   -o DIR          where to write (default ./certs); created with mode 0700
#   -n DEVICES      number of device identities device-0 .. device-(N-1) (default 4)
#   -s SAN          subjectAltName of the router certificate, openssl syntax, comma separated
#                   (default "DNS:localhost,IP:127.0.0.1"). Clients verify the name they connect
#                   to against it: list every host name / address clients use for the router,
#                   e.g. -s "DNS:edge-router.lan,IP:192.168.10.2,IP:127.0.0.1"
#   -d DAYS         validity of every certificate (default 825)
#   -i INSTALL_DIR  directory the files will live in on the target hosts (default: DIR as an
#                   absolute path); the per-identity zenoh snippets below point there
#   -f              overwrite an existing DIR/ca.pem (otherwise refuse, to never replace a CA
#                   by accident)
#
# Writes, in DIR:
#   ca.pem, ca.key                  the CA (keep ca.key offline; only ca.pem is deployed)
#   router.pem, router.key          the router's server certificate (CN router.edge-emu)
#   <id>.pem, <id>.key              one client certificate per identity, CN <id>.edge-emu, for
#                                   id in device-0..device-(N-1), server, adapter, monitor
#   <id>.json5                      a zenoh config snippet for that identity (TLS + mTLS,
#                                   pointing at INSTALL_DIR), for `--zenoh-config`
#   router.json5                    the same for the router (listen certificate, mTLS on)
#
# The CN is what the router's access-control rules match (deploy/zenoh/router.json5,
# subjects.cert_common_names), so an identity's key is its permission to publish on its keys:
# give each host only its own <id>.key. Keys are EC P-256 in PKCS#8, mode 0600.
set -euo pipefail

OUT=./certs
DEVICES=4
SAN="DNS:localhost,IP:127.0.0.1"
DAYS=825
INSTALL=""
FORCE=0

usage() { sed -n '2,30p' "$0" | sed 's/^# \{0,1\}//'; }

while getopts ":o:n:s:d:i:fh" opt; do
  case "$opt" in
    o) OUT=$OPTARG ;;
    n) DEVICES=$OPTARG ;;
    s) SAN=$OPTARG ;;
    d) DAYS=$OPTARG ;;
    i) INSTALL=$OPTARG ;;
    f) FORCE=1 ;;
    h) usage; exit 0 ;;
    :) echo "error: -$OPTARG needs a value" >&2; exit 2 ;;
    *) echo "error: unknown option -$OPTARG (see -h)" >&2; exit 2 ;;
  esac
done
shift $((OPTIND - 1))
if [ $# -gt 0 ]; then echo "error: unexpected argument '$1' (see -h)" >&2; exit 2; fi

command -v openssl >/dev/null 2>&1 || { echo "error: openssl not found (apt-get install openssl)" >&2; exit 1; }
case "$DEVICES" in ''|*[!0-9]*) echo "error: -n needs a non-negative integer, got '$DEVICES'" >&2; exit 2 ;; esac
case "$DAYS" in ''|*[!0-9]*|0) echo "error: -d needs a positive integer, got '$DAYS'" >&2; exit 2 ;; esac

umask 077
mkdir -p "$OUT"
chmod 700 "$OUT"
OUT=$(cd "$OUT" && pwd)
INSTALL=${INSTALL:-$OUT}
INSTALL=${INSTALL%/}

if [ -e "$OUT/ca.pem" ] && [ "$FORCE" -ne 1 ]; then
  echo "error: $OUT/ca.pem exists; use -f to replace the whole CA (all certificates are reissued)" >&2
  exit 1
fi

TMP=$(mktemp -d)
trap 'rm -rf "$TMP"' EXIT

newkey() {  # newkey FILE
  openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null
  chmod 600 "$1"
}

# --- CA
newkey "$OUT/ca.key"
cat >"$TMP/ca.ext" <<EOF
basicConstraints = critical, CA:TRUE, pathlen:0
keyUsage = critical, keyCertSign, cRLSign
subjectKeyIdentifier = hash
EOF
openssl req -new -x509 -key "$OUT/ca.key" -sha256 -days "$DAYS" \
  -subj "/O=edge-emu/CN=edge-emu CA" -extensions v3 \
  -config <(printf '[req]\ndistinguished_name=dn\n[dn]\n[v3]\n'; cat "$TMP/ca.ext") \
  -out "$OUT/ca.pem"

issue() {  # issue NAME CN EKU [SAN]
  local name=$1 cn=$2 eku=$3 san=${4:-}
  newkey "$OUT/$name.key"
  openssl req -new -key "$OUT/$name.key" -subj "/O=edge-emu/CN=$cn" -out "$TMP/$name.csr"
  {
    echo "basicConstraints = critical, CA:FALSE"
    echo "keyUsage = critical, digitalSignature, keyEncipherment"
    echo "extendedKeyUsage = $eku"
    echo "subjectKeyIdentifier = hash"
    echo "authorityKeyIdentifier = keyid, issuer"
    # rustls (zenoh's TLS) checks names against subjectAltName only, never the CN
    if [ -n "$san" ]; then echo "subjectAltName = $san"; else echo "subjectAltName = DNS:$cn"; fi
  } >"$TMP/$name.ext"
  openssl x509 -req -in "$TMP/$name.csr" -CA "$OUT/ca.pem" -CAkey "$OUT/ca.key" \
    -CAcreateserial -CAserial "$TMP/ca.srl" -sha256 -days "$DAYS" \
    -extfile "$TMP/$name.ext" -out "$OUT/$name.pem" 2>/dev/null
  chmod 644 "$OUT/$name.pem"
}

# --- router (server auth; clientAuth too, so a router can also dial another router with it)
issue router router.edge-emu "serverAuth, clientAuth" "$SAN"
cat >"$OUT/router.json5" <<EOF
// zenoh config snippet for the edge-emu router: TLS listener with mandatory client certificates.
// Merge it with the access-control config (deploy/zenoh/router.json5 already has both blocks).
{
  transport: {
    link: {
      tls: {
        root_ca_certificate: "$INSTALL/ca.pem",
        listen_certificate: "$INSTALL/router.pem",
        listen_private_key: "$INSTALL/router.key",
        enable_mtls: true,
      },
      rx: { max_message_size: 67108864 },
    },
  },
}
EOF

# --- clients
IDS=()
for ((k = 0; k < DEVICES; k++)); do IDS+=("device-$k"); done
IDS+=(server adapter monitor)
for id in "${IDS[@]}"; do
  issue "$id" "$id.edge-emu" clientAuth
  cat >"$OUT/$id.json5" <<EOF
// zenoh config snippet for the edge-emu identity '$id' (certificate CN $id.edge-emu).
// Use with: edge-emu ... --connect tls/ROUTER_HOST:7447 --zenoh-config $INSTALL/$id.json5
{
  mode: "client",
  scouting: { multicast: { enabled: false } },
  transport: {
    link: {
      protocols: ["tls"],
      tls: {
        root_ca_certificate: "$INSTALL/ca.pem",
        connect_certificate: "$INSTALL/$id.pem",
        connect_private_key: "$INSTALL/$id.key",
        enable_mtls: true,
        verify_name_on_connect: true,
      },
      // the largest message accepted from the router (zenoh's default: 1 GiB)
      rx: { max_message_size: 67108864 },
    },
  },
}
EOF
done
chmod 644 "$OUT/ca.pem" "$OUT"/*.json5

for f in router "${IDS[@]}"; do
  openssl verify -CAfile "$OUT/ca.pem" "$OUT/$f.pem" >/dev/null
done
echo "wrote CA, router and ${#IDS[@]} client identities to $OUT (router SAN: $SAN)"
echo "deploy ca.pem everywhere, router.{pem,key} on the router host, <id>.{pem,key,json5} on the host of <id>;"
echo "keep ca.key offline."
