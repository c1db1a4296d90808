#!/usr/bin/env bash
# Two network namespaces joined by a veth pair: two "hosts" on one machine, for DDS.
#
#   netns_pair.sh up NAME_A NAME_B     create them: A is 10.231.7.1/24, B is 10.231.7.2/24
#   netns_pair.sh down NAME_A NAME_B   remove them (no error if they are not there)
#   netns_pair.sh ifname NAME          the name of the veth end inside namespace NAME
#
# Both veth ends are created directly inside the namespaces; nothing is added to the root
# namespace. Each namespace gets a multicast route over its veth end, for DDS's default
# multicast discovery. Needs root.
set -eu
set -o errtrace  # the ERR trap in up() also covers the functions it calls

ADDRESS_A=10.231.7.1
ADDRESS_B=10.231.7.2
PREFIX=24

usage() {
    echo "usage: $0 up|down NAME_A NAME_B, or $0 ifname NAME" >&2
    exit 2
}

# "v" and 12 hex digits of the namespace name's SHA-1: unique per name, under 15 characters.
ifname() {
    printf 'v%s' "$(printf '%s' "$1" | sha1sum | cut -c1-12)"
}

down() {
    local name
    for name in "$1" "$2"; do
        # Deleting a namespace destroys the veth end inside it, and with it the peer.
        ip netns delete "$name" 2>/dev/null || true
    done
}

# Links up, and multicast (224.0.0.0/4) out of the veth end. The namespace has no default
# route: without this one a multicast send from a socket that has not chosen its interface
# (IP_MULTICAST_IF) fails with "Network is unreachable". Fast DDS chooses the interface for
# each socket and discovers without the route; other tools may not.
configure() {
    ip -n "$1" link set lo up
    ip -n "$1" link set "$2" up
    ip -n "$1" route add 224.0.0.0/4 dev "$2"
}

up() {
    local a=$1 b=$2
    [ "$a" != "$b" ] || { echo "$0: the two names must differ" >&2; exit 2; }
    local if_a if_b
    if_a=$(ifname "$a")
    if_b=$(ifname "$b")
    # On a failure, remove what this call created, never a namespace that was already there.
    ip netns add "$a"
    trap 'ip netns delete "$a"' ERR
    ip netns add "$b"
    trap 'down "$a" "$b"' ERR
    ip link add "$if_a" netns "$a" type veth peer name "$if_b" netns "$b"
    ip -n "$a" addr add "$ADDRESS_A/$PREFIX" dev "$if_a"
    ip -n "$b" addr add "$ADDRESS_B/$PREFIX" dev "$if_b"
    configure "$a" "$if_a"
    configure "$b" "$if_b"
    trap - ERR
    echo "$a: $if_a $ADDRESS_A/$PREFIX"
    echo "$b: $if_b $ADDRESS_B/$PREFIX"
}

[ $# -ge 1 ] || usage
case $1 in
    up) [ $# -eq 3 ] || usage; up "$2" "$3" ;;
    down) [ $# -eq 3 ] || usage; down "$2" "$3" ;;
    ifname) [ $# -eq 2 ] || usage; ifname "$2"; echo ;;
    *) usage ;;
esac
