"""A stand-in for moma_rt/io/blender_fbx.py in tests that need no Blender: run by a plain Python (so
``MOMA_BLENDER`` is this interpreter), it behaves as ``FAKE_BLENDER`` says.

    ok       writes a file with the binary FBX magic and a result JSON (the GLB's size in it)
    fail     writes half an output, prints a traceback-like message on stderr, exits 3
    garbage  writes a file that is not FBX and a result JSON
    silent   exits 0 without writing anything
    hang     sleeps (for timeout tests)
"""

import json
import os
import sys
import time

glb, out, result, options = sys.argv[1:5]
mode = os.environ.get("FAKE_BLENDER", "ok")
if mode == "hang":
    time.sleep(60)
if mode == "fail":
    with open(out, "wb") as f:
        f.write(b"Kaydara FBX Binary  \0half")
    print("Blender 5.0.1 (fake)\nTraceback (most recent call last):\nRuntimeError: the GLB imported 0 armatures",
          file=sys.stderr)
    sys.exit(3)
if mode in ("ok", "garbage"):
    with open(out, "wb") as f:
        f.write(b"Kaydara FBX Binary  \0\x1a\0" if mode == "ok" else b"; FBX 7.4.0 project file, ASCII")
    with open(result, "w") as f:
        json.dump({"glb_bytes": os.path.getsize(glb), "options": json.loads(options)}, f)
