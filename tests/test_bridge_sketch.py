"""The MCU sketch in firmware_notes/uno-q-imu-bridge.md, checked against Arduino_RouterBridge's real API.

No arduino-cli with the arduino:zephyr core is available on the development machine, so the sketch is
not compiled here. Instead: every ``Bridge.<name>(`` call must be a public method of ``BridgeClass`` in
arduino-libraries/Arduino_RouterBridge ``src/bridge.h`` (read at commit 018b569, the 0.3 line),
``call`` results must be consumed with ``.result(...)`` (RpcResult), and each provided function's
parameter count must match what the Linux transport sends.
"""

import os
import re

from spiderbot_rt.sim.bridge import SKETCH_METHODS

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
NOTE = os.path.join(REPO, "firmware_notes", "uno-q-imu-bridge.md")

# public members of BridgeClass (src/bridge.h) and of RpcResult, which call() returns
BRIDGE_API = {"begin", "provide", "provide_safe", "call", "notify", "update", "setTimeout",
              "get_error_message", "get_error_code", "get_last_client_error"}
RPC_RESULT_API = {"result"}


def sketch() -> str:
    text = open(NOTE).read()
    blocks = re.findall(r"```cpp\n(.*?)```", text, re.S)
    assert len(blocks) == 1, "exactly one cpp block: the sketch"
    return blocks[0]


def test_every_bridge_call_exists_in_the_library():
    src = sketch()
    used = set(re.findall(r"\bBridge\.(\w+)\s*\(", src))
    assert used, "the sketch uses the Bridge"
    assert used <= BRIDGE_API, f"not in Arduino_RouterBridge: {sorted(used - BRIDGE_API)}"
    assert "Bridge.error" not in src


def test_call_results_are_consumed_through_rpcresult():
    src = sketch()
    for m in re.finditer(r"Bridge\.call\(", src):
        depth, i = 1, m.end()
        while depth:
            depth += {"(": 1, ")": -1}.get(src[i], 0)
            i += 1
        tail = re.match(r"\.(\w+)\(", src[i:])
        assert tail and tail.group(1) in RPC_RESULT_API, src[m.start():i + 20]


def test_provided_functions_match_what_linux_sends():
    src = sketch()
    provided = dict(re.findall(r"Bridge\.provide(?:_safe)?\(\"(\w+)\",\s*(\w+)\)", src))
    assert set(provided) == set(SKETCH_METHODS)
    for name, fn in provided.items():
        sig = re.search(rf"\b\w+\s+{fn}\(([^)]*)\)\s*{{", src)
        assert sig, f"{fn} is defined"
        params = [p for p in sig.group(1).split(",") if p.strip()]
        assert len(params) == SKETCH_METHODS[name], (name, params)
    # the stream's notify carries the 7 fields the transport unpacks
    notify = re.search(r"Bridge\.notify\(\"imu\",([^;]*)\);", src)
    assert notify and len(notify.group(1).split(",")) == 7
    # status is returned in-band: a struct serialised as [ok, errno, data]
    assert re.search(r"MSGPACK_DEFINE\(ok, err, data\)", src)
