"""Prints READY with its own pid and the pid of a grandchild it leaves running, then waits forever."""
import subprocess
import sys
import time

child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(600)"])
print(f"READY forker pid={__import__('os').getpid()} child={child.pid}", flush=True)
while True:
    time.sleep(60)
