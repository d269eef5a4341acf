#!/bin/sh
# The Java TD-FALCON's per-decision latency (FalconBench.java, this folder), for comparison
# with ours (scripts/bench_falcon.py --java scripts/java_falcon). Needs a JDK (javac 17 used)
# and the Java library's sources, unmodified, in ./src (see README.md here). Builds once.
# Usage: ./run.sh [sizes...]   (default 20 35 100 1000 10000); -Deps / -Dreps via JAVA_OPTS
set -e
cd "$(dirname "$0")"
if [ ! -f src/com/github/cschen1205/falcon/TDFalcon.java ]; then
    echo "missing src/com/github/cschen1205/falcon/*.java: see README.md in $(pwd)" >&2
    exit 2
fi
if [ ! -f build/FalconBench.class ] || [ FalconBench.java -nt build/FalconBench.class ]; then
    rm -rf build && mkdir -p build
    javac -d build $(find src -name '*.java') FalconBench.java
fi
exec java -Xms512m -Xmx1g -XX:+UseSerialGC $JAVA_OPTS -cp build FalconBench "$@"
