"""The synthetic city as a task: simulated once into a folder, reused while it is there."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from prefect import get_run_logger, task
from prefect.cache_policies import NO_CACHE

from tasks.artifacts import artifact_key, progress_reporter


@task(name="simulate-city", task_run_name="simulate {length_m} m into {out_dir}", cache_policy=NO_CACHE)
def simulate_city(out_dir: str, length_m: float = 600.0, seed: int = 0, profile: str = "urbannav",
                  options: dict[str, Any] | None = None) -> str:
    """``out_dir/city.yaml``, simulating the city first when the folder does not hold one.

    An existing city is used as it is (whatever length it was simulated with), so a nightly build
    compares like with like; delete the folder to simulate anew.
    """
    from agloc.synthetic import simulate

    log = get_run_logger()
    city_file = Path(out_dir) / "city.yaml"
    if city_file.is_file():
        log.info("synthetic city already in %s: using it", out_dir)
        return str(city_file.resolve())
    stages = ("scene", "als", "lidar", "camera")
    bar = progress_reporter(artifact_key("synthetic", "simulation-progress"), f"simulating {length_m:.0f} m")

    def progress(stage: str, done: int, total: int) -> None:
        k = stages.index(stage) if stage in stages else 0
        bar((k + done / max(1, total)) / len(stages), f"{stage} {done}/{total}")

    summary = simulate(Path(out_dir), length_m=length_m, seed=seed, profile=profile, progress=progress,
                       **(options or {}))
    bar(1.0, "done")
    log.info("simulated %.0f m into %s (bag %s)", summary.length_m, out_dir, summary.bag.name)
    return str(Path(summary.city_file).resolve())
