#!/usr/bin/env bash
# Simulated hosts on one machine: K network namespaces P0..P(K-1) on one Linux bridge, so
# DDS traffic between them goes over a (virtual) network that can be cut and healed.
# Usage (as root):
#   scripts/netns_hosts.sh up K [--prefix P] [--subnet N]   K hosts, addresses 10.N.0.<i+1>/24
#   scripts/netns_hosts.sh down [--prefix P]                remove them (nothing there: fine)
#   scripts/netns_hosts.sh exec I CMD...                    run CMD in host I
#   scripts/netns_hosts.sh cut I | heal I                   take host I's link down / up
#   scripts/netns_hosts.sh status                           hosts, addresses, link states
# The prefix (default lbhost, or $LB_NETNS_PREFIX) names everything: namespaces P<i>, bridge
# Pb, veth Pv<i> (in the namespace) and its bridge-side peer Pp<i>. N (1-254) defaults to a
# number derived from the prefix, so two prefixes get two subnets.
# Start a host's processes while its link is up: a Fast DDS participant created while its host
# was cut found no one after `heal` either (measured: nothing in 36 s).
set -euo pipefail

die() { echo "netns_hosts: $*" >&2; exit 1; }
usage() { die "usage: $0 up K|down|exec I CMD...|cut I|heal I|status [--prefix P] [--subnet N]"; }

[ $# -ge 1 ] || usage
cmd="$1"; shift
prefix="${LB_NETNS_PREFIX:-lbhost}"
subnet=''
args=()
while [ $# -gt 0 ]; do
  case "$1" in
    --prefix) [ $# -ge 2 ] || die "--prefix needs a value"; prefix="$2"; shift 2 ;;
    --prefix=*) prefix="${1#*=}"; shift ;;
    --subnet) [ $# -ge 2 ] || die "--subnet needs a value"; subnet="$2"; shift 2 ;;
    --subnet=*) subnet="${1#*=}"; shift ;;
    *) if [ "$cmd" = exec ] && [ ${#args[@]} -ge 1 ]; then args+=("$@"); break; fi
       args+=("$1"); shift ;;
  esac
done

# Interface names are at most 15 characters: prefix (<= 11) + 'p' + host number (<= 3 digits).
# The prefix ends in a letter so that host 1 of 'a1' and host 11 of 'a' cannot both be 'a11'.
[[ "$prefix" =~ ^[A-Za-z]([A-Za-z0-9]{0,9}[A-Za-z])?$ ]] \
  || die "bad prefix '$prefix' (1-11 letters and digits, first and last a letter)"
[ "$(id -u)" -eq 0 ] || die "must run as root (network namespaces need CAP_NET_ADMIN)"
command -v ip >/dev/null 2>&1 \
  || die "the ip command is missing (Debian/Ubuntu: apt-get install iproute2)"

bridge="${prefix}b"
is_index() { [[ "$1" =~ ^(0|[1-9][0-9]{0,2})$ ]]; }
hosts() {  # the host numbers of this prefix, sorted
  ip netns list | awk '{print $1}' | sed -n "s/^${prefix}\([0-9]\{1,3\}\)\$/\1/p" | sort -n
}
host_ns() {  # the namespace of host $1; it must exist
  is_index "$1" || die "bad host number '$1'"
  [ -e "/run/netns/${prefix}$1" ] \
    || die "no host $1 with prefix $prefix (scripts/netns_hosts.sh status --prefix $prefix)"
  echo "${prefix}$1"
}
link_state() {  # the administrative state of interface $1
  local flags; flags="$(ip -o link show dev "$1" 2>/dev/null)" || true
  [[ "$flags" =~ [\<,]UP[,\>] ]] && echo up || echo down
}

remove() {  # every namespace and the bridge of this prefix; prints how many hosts
  local n=0 i pids
  for i in $(hosts); do
    # A process still inside keeps the namespace (and its veth) alive after `ip netns delete`:
    # say so, and delete the veth from this side so that nothing of it stays on the bridge.
    pids="$(ip netns pids "${prefix}${i}" 2>/dev/null | tr '\n' ' ')"
    [ -z "$pids" ] || echo "netns_hosts: warning: still running in ${prefix}${i}, now cut" \
      "off: pids ${pids% }" >&2
    ip link delete "${prefix}p${i}" 2>/dev/null || true
    ip netns delete "${prefix}${i}"
    n=$((n + 1))
  done
  if ip link show dev "$bridge" >/dev/null 2>&1; then ip link delete "$bridge"; fi
  echo "$n"
}

case "$cmd" in
  up)
    [ ${#args[@]} -eq 1 ] || die "usage: $0 up K [--prefix P] [--subnet N]"
    k="${args[0]}"
    [[ "$k" =~ ^[1-9][0-9]{0,2}$ ]] && [ "$k" -le 250 ] || die "bad K '$k' (1-250 hosts)"
    if [ -z "$subnet" ]; then
      subnet=$(( $(printf '%s' "$prefix" | cksum | cut -d' ' -f1) % 200 + 20 ))
    fi
    [[ "$subnet" =~ ^[1-9][0-9]{0,2}$ ]] && [ "$subnet" -le 254 ] \
      || die "bad --subnet '$subnet' (1-254: addresses 10.N.0.x)"
    if ip link show dev "$bridge" >/dev/null 2>&1 || [ -n "$(hosts)" ]; then
      die "hosts with prefix $prefix exist already (scripts/netns_hosts.sh down --prefix $prefix)"
    fi
    trap 'remove >/dev/null 2>&1 || true; die "up failed; removed the hosts made so far"' ERR
    ip link add "$bridge" type bridge
    # No IGMP snooping: the bridge floods the DDS discovery multicast to every port.
    ip link set dev "$bridge" type bridge mcast_snooping 0
    ip link set dev "$bridge" up
    for ((i = 0; i < k; i++)); do
      ns="${prefix}${i}"
      ip netns add "$ns"
      ip link add "${prefix}v${i}" type veth peer name "${prefix}p${i}"
      ip link set dev "${prefix}v${i}" netns "$ns"
      ip link set dev "${prefix}p${i}" master "$bridge" up
      ip -n "$ns" link set dev lo up
      ip -n "$ns" addr add "10.${subnet}.0.$((i + 1))/24" dev "${prefix}v${i}"
      ip -n "$ns" link set dev "${prefix}v${i}" up
      ip -n "$ns" route add 224.0.0.0/4 dev "${prefix}v${i}"
    done
    echo "netns_hosts: $k hosts ${prefix}0..${prefix}$((k - 1)) on bridge $bridge," \
      "10.${subnet}.0.0/24"
    ;;
  down)
    [ ${#args[@]} -eq 0 ] || die "usage: $0 down [--prefix P]"
    echo "netns_hosts: removed $(remove) hosts with prefix $prefix"
    ;;
  exec)
    [ ${#args[@]} -ge 2 ] || die "usage: $0 exec I CMD..."
    ns="$(host_ns "${args[0]}")"
    exec ip netns exec "$ns" "${args[@]:1}"
    ;;
  cut|heal)
    [ ${#args[@]} -eq 1 ] || die "usage: $0 $cmd I"
    ns="$(host_ns "${args[0]}")"
    state=$([ "$cmd" = cut ] && echo down || echo up)
    ip link set dev "${prefix}p${args[0]}" "$state"
    echo "netns_hosts: host ${args[0]} ($ns) link $state"
    ;;
  status)
    [ ${#args[@]} -eq 0 ] || die "usage: $0 status [--prefix P]"
    list="$(hosts)"
    if [ -z "$list" ]; then echo "netns_hosts: no hosts with prefix $prefix"; exit 0; fi
    echo "bridge $bridge: $(link_state "$bridge")"
    for i in $list; do
      addr=$(ip -n "${prefix}${i}" -4 -o addr show dev "${prefix}v${i}" 2>/dev/null \
             | awk '{print $4}')
      echo "host $i  ${prefix}${i}  ${addr:-no address}  link $(link_state "${prefix}p${i}")"
    done
    ;;
  *) usage ;;
esac
