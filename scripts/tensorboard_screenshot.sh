#!/usr/bin/env bash
# Screenshot of TensorBoard showing robofft runs, in headless Chromium (how results/robomimic_lift/tensorboard.png
# was made). Not part of the tests: the event files are checked by TensorBoard's own reader there
# (robofft/tests/cli/observe.rs). Installs Debian's chromium and playwright-core (npm) on first use.
#   bash scripts/tensorboard_screenshot.sh results/robomimic_lift/runs out.png ['eval/success$|clip_fraction$']
set -euo pipefail
cd "$(dirname "$0")/.."
logdir=${1:?usage: tensorboard_screenshot.sh LOGDIR OUT.png [TAG_REGEX]}
out=${2:?usage: tensorboard_screenshot.sh LOGDIR OUT.png [TAG_REGEX]}
tags=${3:-'eval/success$|clip_fraction$'}
bash scripts/setup_test_env.sh >/dev/null # .venv-ref holds tensorboard
command -v chromium >/dev/null || apt-get install -y -q chromium >/dev/null
pw=${XDG_CACHE_HOME:-$HOME/.cache}/robofft-playwright
[ -d "$pw/node_modules/playwright-core" ] || { mkdir -p "$pw" && npm install --silent --prefix "$pw" playwright-core@1.64.1; }
port=${PORT:-6006}
.venv-ref/bin/tensorboard --logdir "$logdir" --host 127.0.0.1 --port "$port" >/dev/null 2>&1 &
tb=$!
trap 'kill $tb 2>/dev/null' EXIT
for _ in $(seq 60); do curl -sf "127.0.0.1:$port/data/runs" >/dev/null && break; sleep 1; done
q=$(python3 -c 'import sys,urllib.parse as u; print(u.quote(sys.argv[1], safe=""))' "$tags")
# forceSVG: headless Chromium has no WebGL, TensorBoard's default line renderer; the step axis is env steps
# (the by_env_steps runs), no smoothing, outliers kept in the y range.
NODE_PATH="$pw/node_modules" node - "http://127.0.0.1:$port/?forceSVG=true&runFilter=by_env_steps&tagFilter=$q&smoothing=0#timeseries" "$out" <<'JS'
const { chromium } = require('playwright-core');
(async () => {
  const b = await chromium.launch({ executablePath: '/usr/bin/chromium', args: ['--no-sandbox'] });
  const p = await b.newPage({ viewport: { width: 1500, height: 760 } });
  await p.goto(process.argv[2], { waitUntil: 'networkidle' });
  await p.waitForTimeout(6000);
  await p.getByText('Ignore outliers in chart scaling').click();
  await p.waitForTimeout(1500);
  await p.screenshot({ path: process.argv[3] });
  await b.close();
})();
JS
echo "wrote $out"
