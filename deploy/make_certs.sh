#!/usr/bin/env bash
# Make a local certificate authority and one certificate per identity, for the secure mode
# (`deploy/run_all.sh --secure DIR`, `deepipc <tool> --secure DIR`).
#
#   deploy/make_certs.sh DIR                     the CA, the router and every role of the process list
#   deploy/make_certs.sh DIR NAME...             the CA (made once, then reused) and these names only
#   ROUTER_HOSTS="10.0.0.1,vehicle.lan" deploy/make_certs.sh DIR router      a router other hosts reach by
#                                                 address or name (always also localhost and 127.0.0.1)
#
# Every identity's certificate carries its name as the common name (CN): that name is what the router's access
# control grants (bus/acl.py says who may publish, subscribe and query what). A name that starts with
# "router" is a router's: it may serve TLS (listen) and connect to another router. Files, per NAME:
#   DIR/ca.pem                 the CA certificate (public; every process needs it)
#   DIR/ca-key.pem             the CA's private key: keep it OFF the vehicle (it signs new identities)
#   DIR/NAME.pem, NAME-key.pem the identity's certificate and private key (0600): copy only to the host that runs it
# Existing files are never overwritten (delete one to make it again); the script stops at the first error.
# Uses the openssl command line (OpenSSL 1.1.1 or 3.x); keys are ECDSA P-256, certificates valid 825 days.
set -euo pipefail
umask 077

if [ $# -lt 1 ] || [ "$1" = "-h" ] || [ "$1" = "--help" ]; then
    sed -n '2,17p' "$0" | sed 's/^# \{0,1\}//'
    exit 2
fi
command -v openssl >/dev/null 2>&1 || { echo "error: the openssl command is required (apt-get install openssl)" >&2; exit 2; }

dir="$1"; shift
here="$(cd "$(dirname "$0")/.." && pwd)"
if [ $# -eq 0 ]; then
    # The default names come from the one place that knows the roles (the process list and bus/acl.py).
    py="${PYTHON_BIN:-}"
    if [ -z "$py" ]; then
        if [ -x "$here/.venv/bin/python" ]; then py="$here/.venv/bin/python"; else py="python3"; fi
    fi
    mapfile -t names < <(cd "$here" && "$py" -m bus.acl identities)
    [ ${#names[@]} -gt 0 ] || { echo "error: could not list the roles (python -m bus.acl identities)" >&2; exit 2; }
else
    names=("$@")
fi
days=825
mkdir -p "$dir"
chmod 700 "$dir"

if [ ! -f "$dir/ca.pem" ]; then
    [ ! -f "$dir/ca-key.pem" ] || { echo "error: $dir/ca-key.pem exists without ca.pem; remove it" >&2; exit 2; }
    openssl ecparam -name prime256v1 -genkey -noout -out "$dir/ca-key.pem"
    openssl req -x509 -new -key "$dir/ca-key.pem" -sha256 -days 3650 -subj "/CN=deepipc-ca" \
        -addext "basicConstraints=critical,CA:TRUE,pathlen:0" -addext "keyUsage=critical,keyCertSign,cRLSign" \
        -out "$dir/ca.pem"
    echo "made $dir/ca.pem (CA key $dir/ca-key.pem: keep it off the vehicle)"
elif [ ! -f "$dir/ca-key.pem" ]; then
    echo "error: $dir/ca.pem exists but not its key $dir/ca-key.pem (needed to sign new identities)" >&2
    exit 2
fi

for name in "${names[@]}"; do
    if ! [[ "$name" =~ ^[A-Za-z0-9_-]+$ ]]; then
        echo "error: identity name '$name': letters, digits, '_' and '-' only" >&2
        exit 2
    fi
    if [ -f "$dir/$name.pem" ]; then
        echo "kept $dir/$name.pem (exists)"
        continue
    fi
    ext="$(mktemp)"
    trap 'rm -f "$ext"' EXIT
    if [[ "$name" == router* ]]; then
        # A router listens (server) and may connect to another router (client); other hosts check its name.
        san="DNS:localhost,IP:127.0.0.1"
        IFS=',' read -r -a hosts <<< "${ROUTER_HOSTS:-}"
        for h in "${hosts[@]}"; do
            [ -n "$h" ] || continue
            if [[ "$h" =~ ^[0-9.]+$ || "$h" == *:* ]]; then san="$san,IP:$h"; else san="$san,DNS:$h"; fi
        done
        printf '%s\n' "basicConstraints=critical,CA:FALSE" "keyUsage=critical,digitalSignature" \
            "extendedKeyUsage=serverAuth,clientAuth" "subjectAltName=$san" > "$ext"
    else
        printf '%s\n' "basicConstraints=critical,CA:FALSE" "keyUsage=critical,digitalSignature" \
            "extendedKeyUsage=clientAuth" "subjectAltName=DNS:$name" > "$ext"
    fi
    openssl ecparam -name prime256v1 -genkey -noout -out "$dir/$name-key.tmp"
    # rustls reads PKCS#8 keys most reliably
    openssl pkcs8 -topk8 -nocrypt -in "$dir/$name-key.tmp" -out "$dir/$name-key.pem"
    rm -f "$dir/$name-key.tmp"
    openssl req -new -key "$dir/$name-key.pem" -subj "/CN=$name" -out "$dir/$name.csr"
    openssl x509 -req -in "$dir/$name.csr" -CA "$dir/ca.pem" -CAkey "$dir/ca-key.pem" -CAcreateserial \
        -days "$days" -sha256 -extfile "$ext" -out "$dir/$name.pem" 2>/dev/null
    rm -f "$dir/$name.csr" "$ext"
    chmod 600 "$dir/$name-key.pem"
    chmod 644 "$dir/$name.pem"
    echo "made $dir/$name.pem"
done
chmod 644 "$dir/ca.pem"
