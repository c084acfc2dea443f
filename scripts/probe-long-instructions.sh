#!/bin/bash
# Issue 46 probe: a 2 KB, a 100 KB and a 1 MB instruction must be refused cheaply (413) and the
# server must keep answering; peak RSS from /proc/PID/status (Linux).
# usage: scripts/probe-long-instructions.sh BIN CONFIG (a stateless config): starts `BIN serve`,
# sends 2 KB / 100 KB / 1 MB instructions, then a normal request (with a 2-value proprio, which
# targets without one ignore); prints status, time and the server's peak RSS (VmHWM) after each.
BIN=$1; CFG=$2
cd "$(dirname "$0")/.."
TMP=$(mktemp -d)
$BIN serve --config $CFG --port 0 > $TMP/serve.out 2>$TMP/serve.err &
PID=$!
for i in $(seq 100); do grep -q listening $TMP/serve.out 2>/dev/null && break; sleep 0.2; done
ADDR=$(grep -o 'http://[0-9.:]*' $TMP/serve.out | head -1)
echo "server pid $PID at $ADDR; start VmHWM $(grep VmHWM /proc/$PID/status | awk '{print $2, $3}')"
python3 - "$ADDR" "$PID" <<'PY'
import base64, json, sys, time, urllib.request, urllib.error
addr, pid = sys.argv[1], sys.argv[2]
def hwm():
    try:
        return [l.split()[1] + " kB" for l in open(f"/proc/{pid}/status") if l.startswith("VmHWM")][0]
    except Exception:
        return "process gone"
img = {"__numpy__": base64.b64encode(bytes((i * 7) % 251 for i in range(64 * 64 * 3))).decode(), "dtype": "|u1", "shape": [64, 64, 3]}
for name, n in [("2 KB", 2 << 10), ("100 KB", 100 << 10), ("1 MB", 1 << 20), ("normal", 0)]:
    instr = ("pick up the soup " * (n // 17 + 1))[:n] if n else "pick up the alphabet soup and place it in the basket"
    body = json.dumps({"image": img, "instruction": instr, "proprio": [0.0387, -0.0387]}).encode()
    t = time.monotonic()
    try:
        r = urllib.request.urlopen(urllib.request.Request(addr + "/act", body, {"Content-Type": "application/json"}), timeout=120)
        status, text = r.status, r.read()[:120]
    except urllib.error.HTTPError as e:
        status, text = e.code, e.read()[:160]
    except Exception as e:
        status, text = "no answer", repr(e)[:160]
    print(f"{name:7s} status {status} in {time.monotonic() - t:.3f} s, server VmHWM {hwm()}: {text!r}")
PY
kill $PID 2>/dev/null; wait $PID 2>/dev/null; echo "server exit: $?"; tail -2 $TMP/serve.err | cut -c1-200
rm -rf "$TMP"
