#!/bin/sh
# make-certs.sh: a certificate authority and the TLS certificates of a lab's Zenoh set-up.
#
#   deploy/zenoh/make-certs.sh [-o DIR] [-d DAYS] [-c IDENTITY]... [-r] [-f] [ROUTER_NAME]...
#
#   ROUTER_NAME  a host name or IP address by which the other hosts reach the router, added to
#                the router certificate's subject alternative names beside localhost and
#                127.0.0.1 (clients check the name they connect to against this list).
#   -o DIR       where the files go (default: the certs/ folder beside this script).
#   -c IDENTITY  a client certificate for IDENTITY (its common name, which the router's
#                access_control matches); repeatable. Without -c: the identities of the
#                example set-up (capture-hframe, capture-mock, denoise, operator, viewer).
#   -r           the router certificate only, no client certificates.
#   -d DAYS      validity of new certificates (default 825; the CA gets 10 years).
#   -f           make new certificates even where they exist (rotation): the named identities'
#                (-c, or the example ones), and the router's unless -c is given without a
#                ROUTER_NAME. The CA is kept unless you delete ca.key yourself.
#
# Examples: `make-certs.sh router.lab 192.168.10.2` (everything, first time);
# `make-certs.sh -c capture-rig3` (one more host); `make-certs.sh -f -c viewer` (a new viewer
# certificate); `make-certs.sh -f -r router.lab` (a new router certificate).
#
# It writes, in DIR: ca.pem and ca.key (the CA; keep ca.key off the lab hosts), router.pem and
# router.key, and IDENTITY.pem and IDENTITY.key for each client. Existing files are kept (run
# it again with a new -c to add a host), so one CA signs everything. Keys are ECDSA P-256,
# readable by their owner only. DIR gets a .gitignore so that no key lands in version control.
#
# Copy to each host only what it needs: ca.pem and its own IDENTITY.pem/.key (the router:
# ca.pem, router.pem, router.key).
set -eu

here=$(cd "$(dirname "$0")" && pwd)
out="$here/certs"
days=825
force=0
router_only=0
identities=""
while getopts "o:d:c:rfh" opt; do
    case "$opt" in
        o) out=$OPTARG ;;
        d) days=$OPTARG ;;
        c)
            case "$OPTARG" in
                ""|*[!A-Za-z0-9._-]*)
                    echo "make-certs.sh: identity '$OPTARG': use letters, digits, '.', '_' and '-' only" >&2
                    exit 2 ;;
                router|ca)
                    echo "make-certs.sh: identity '$OPTARG' is reserved for the router/CA files" >&2
                    exit 2 ;;
            esac
            identities="$identities $OPTARG" ;;
        r) router_only=1 ;;
        f) force=1 ;;
        h) sed -n '2,/^set -eu/p' "$0" | sed '$d; s/^# \{0,1\}//'; exit 0 ;;
        *) echo "usage: $0 [-o DIR] [-d DAYS] [-c IDENTITY]... [-r] [-f] [ROUTER_NAME]..." >&2; exit 2 ;;
    esac
done
shift $((OPTIND - 1))
# renew the router's certificate with -f unless only clients were named
renew_router=$force
[ -z "$identities" ] || [ $# -gt 0 ] || renew_router=0
[ -n "$identities" ] || identities="capture-hframe capture-mock denoise operator viewer"
[ "$router_only" = 0 ] || identities=""

if ! command -v openssl >/dev/null 2>&1; then
    echo "make-certs.sh: openssl is not installed (Debian/Ubuntu: apt-get install openssl)" >&2
    exit 1
fi

mkdir -p "$out"
umask 077
[ -f "$out/.gitignore" ] || printf '# private keys and certificates: never commit them\n*\n' > "$out/.gitignore"
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT

newkey() {
    openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null
}

# sign NAME KEY CERT EXTFILE: a certificate for the key, signed by the CA
sign() {
    openssl req -new -key "$2" -subj "/O=capture-service lab/CN=$1" -out "$tmp/$1.csr"
    openssl x509 -req -in "$tmp/$1.csr" -CA "$out/ca.pem" -CAkey "$out/ca.key" \
        -CAcreateserial -CAserial "$tmp/ca.srl" -days "$days" -sha256 \
        -extfile "$4" -out "$3" 2>/dev/null
}

if [ ! -f "$out/ca.key" ]; then
    newkey "$out/ca.key"
    # rustls (inside Zenoh) needs a v3 CA: basicConstraints CA:TRUE and keyCertSign
    openssl req -x509 -new -key "$out/ca.key" -sha256 -days 3650 \
        -subj "/O=capture-service lab/CN=capture-service lab CA" \
        -addext "basicConstraints=critical,CA:TRUE" \
        -addext "keyUsage=critical,keyCertSign,cRLSign" \
        -out "$out/ca.pem"
    echo "made the CA: $out/ca.pem"
fi

if [ "$renew_router" = 1 ] || [ ! -f "$out/router.pem" ]; then
    # clients verify the router by subject alternative name (the common name is not looked at)
    san="DNS:localhost,IP:127.0.0.1"
    for host in "$@"; do
        case "$host" in
            *[!0-9.]*) case "$host" in *:*) san="$san,IP:$host" ;; *) san="$san,DNS:$host" ;; esac ;;
            *) san="$san,IP:$host" ;;
        esac
    done
    cat > "$tmp/router.ext" <<EOF
basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=serverAuth,clientAuth
subjectAltName=$san
EOF
    newkey "$out/router.key"
    sign router "$out/router.key" "$out/router.pem" "$tmp/router.ext"
    echo "made the router certificate ($san): $out/router.pem"
elif [ $# -gt 0 ]; then
    echo "kept the existing router certificate: add -f to make one for $*" >&2
fi

cat > "$tmp/client.ext" <<EOF
basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=clientAuth
EOF
for name in $identities; do
    if [ "$force" = 1 ] || [ ! -f "$out/$name.pem" ]; then
        newkey "$out/$name.key"
        sign "$name" "$out/$name.key" "$out/$name.pem" "$tmp/client.ext"
        echo "made the client certificate of $name: $out/$name.pem"
    fi
done
chmod 644 "$out"/*.pem
