"""Write the notebooks in notebooks/ (code cells only, no outputs: CI executes them)."""

from pathlib import Path

import nbformat
from nbformat.v4 import new_code_cell, new_markdown_cell, new_notebook

NOTEBOOKS = {
    "01_quickstart.ipynb": [
        new_markdown_cell(
            "# fdvla-gym quickstart\n\nMake an env, look through both cameras, run the scripted expert "
            "and plot the wrist F/T reading during contact."
        ),
        new_code_cell(
            "import os\n\n"
            "import gymnasium as gym\n"
            "import matplotlib.pyplot as plt\n"
            "import numpy as np\n\n"
            "import fdvla_gym\n\n"
            "IMAGE_SIZE = int(os.environ.get('FDVLA_NOTEBOOK_IMAGE_SIZE', 128))\n"
            "print(fdvla_gym.ENV_IDS)"
        ),
        new_code_cell(
            "env = gym.make('fdvla_gym/PressButton-v1', image_size=IMAGE_SIZE)\n"
            "obs, info = env.reset(seed=0)\n"
            "print(obs['instruction'], obs['state'].shape, obs['force'].shape)\n"
            "fig, axes = plt.subplots(1, 2, figsize=(6, 3))\n"
            "for ax, cam in zip(axes, ['main', 'wrist']):\n"
            "    ax.imshow(obs['images'][cam]); ax.set_title(cam); ax.axis('off')\n"
            "plt.show()"
        ),
        new_code_cell(
            "expert = env.unwrapped.make_expert(seed=0)\n"
            "measured, true = [], []\n"
            "while True:\n"
            "    obs, reward, terminated, truncated, info = env.step(expert.act(obs))\n"
            "    measured.append(obs['force']); true.append(info['force_true'])\n"
            "    if terminated or truncated:\n"
            "        break\n"
            "print('success:', info['is_success'], 'steps:', len(measured))\n"
            "measured = np.concatenate(measured); true = np.concatenate(true)\n"
            "t = np.arange(len(measured)) / 240.0\n"
            "plt.figure(figsize=(7, 3))\n"
            "plt.plot(t, measured[:, 2], lw=0.5, label='fz measured (ur5e profile)')\n"
            "plt.plot(t, true[:, 2], lw=1.5, label='fz true')\n"
            "plt.xlabel('time [s]'); plt.ylabel('force [N]'); plt.legend(); plt.show()\n"
            "assert info['is_success']"
        ),
        new_code_cell(
            "for mode in ['novel_background', 'visual_perturbation']:\n"
            "    other = gym.make('fdvla_gym/PressButton-v1', image_size=IMAGE_SIZE, appearance=mode)\n"
            "    o, _ = other.reset(seed=0)\n"
            "    plt.figure(figsize=(3, 3)); plt.imshow(o['images']['main']); plt.title(mode); plt.axis('off')\n"
            "    other.close()\n"
            "plt.show()\n"
            "env.close()"
        ),
    ],
    "02_force_distillation.ipynb": [
        new_markdown_cell(
            "# Force distillation\n\nCollect a few demos, train a tiny FD-VLA, and compare the force token "
            "its FDM predicts from vision and state with the token encoded from the real sensor."
        ),
        new_code_cell(
            "import os\n"
            "import tempfile\n\n"
            "import matplotlib.pyplot as plt\n\n"
            "from fdvla_gym.data import collect\n"
            "from fdvla_gym.force_tracking import force_token_tracking\n"
            "from fdvla_gym.train import train_agent\n\n"
            "EPISODES = int(os.environ.get('FDVLA_NOTEBOOK_EPISODES', 2))\n"
            "STEPS = int(os.environ.get('FDVLA_NOTEBOOK_STEPS', 30))\n"
            "work = tempfile.mkdtemp()\n"
            "collect('PressButton', EPISODES, f'{work}/data', image_size=32, progress=False)"
        ),
        new_code_cell(
            "result = train_agent('fdvla', f'{work}/data', preset='smoke', steps=STEPS, out_dir=f'{work}/run', progress=False)\n"
            "print(result['checkpoint'])"
        ),
        new_code_cell(
            "report = force_token_tracking(result['checkpoint'], 'PressButton', episodes=1, image_size=32)\n"
            "print({k: v for k, v in report.items() if k != 'trace'})\n"
            "trace = report['trace']\n"
            "fig, axes = plt.subplots(1, 2, figsize=(9, 3))\n"
            "axes[0].plot(trace['cosine']); axes[0].set_title('cos(f_pF, f_aF) per step')\n"
            "axes[1].plot(trace['measured_fz'], label='measured fz'); axes[1].plot(trace['readout_fz'], label='linear read-out of f_pF')\n"
            "axes[1].legend(); plt.show()"
        ),
    ],
    "03_benchmark.ipynb": [
        new_markdown_cell(
            "# Benchmark results\n\nLoad `results/benchmark.json` (written by `fdvla-gym benchmark`) and plot "
            "the reference, main, ablation and generalisation tables: each cell is the mean over training "
            "seeds with its 95% interval, on evaluation seeds shared by every agent."
        ),
        new_code_cell(
            "import json\n"
            "import os\n"
            "from pathlib import Path\n\n"
            "import matplotlib.pyplot as plt\n"
            "import pandas as pd\n\n"
            "path = Path(os.environ.get('FDVLA_BENCHMARK_JSON', 'results/benchmark.json'))\n"
            "summary = json.loads(path.read_text())\n"
            "print(summary['preset'], summary['protocol'])\n\n"
            "def table(name):\n"
            "    rows = [{'model': r['label'], **{t: (c['rate'] if c else None) for t, c in r['cells'].items()},\n"
            "             'mean': r['mean']['rate'] if r['mean'] else None} for r in summary['tables'][name]]\n"
            "    return pd.DataFrame(rows).set_index('model')\n\n"
            "reference = table('reference')\n"
            "reference"
        ),
        new_code_cell(
            "main = table('main')\n"
            "pd.concat([reference, main]).drop(columns='mean').plot.bar(figsize=(8, 3), ylim=(0, 1), title='success rate'); plt.show()\n"
            "main"
        ),
        new_code_cell(
            "print(table('ablation'))\n"
            "diffs = [{'difference': c['label'], **{t: (d['diff'] if d else None) for t, d in c['per_task'].items()}}\n"
            "         for group in summary['comparisons'].values() for c in group]\n"
            "pd.DataFrame(diffs).set_index('difference')"
        ),
        new_code_cell("table('generalisation')"),
    ],
}


def main() -> None:
    out = Path(__file__).resolve().parents[1] / "notebooks"
    out.mkdir(exist_ok=True)
    for name, cells in NOTEBOOKS.items():
        nb = new_notebook(cells=cells)
        nb.metadata["kernelspec"] = {
            "name": "python3",
            "display_name": "Python 3",
            "language": "python",
        }
        nbformat.write(nb, out / name)
        print("wrote", out / name)


if __name__ == "__main__":
    main()
