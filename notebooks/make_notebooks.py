"""Write the notebooks of this folder (outputs stripped): python notebooks/make_notebooks.py"""

from pathlib import Path

import nbformat as nbf

cells = []


def md(text):
    cells.append(nbf.v4.new_markdown_cell(text))


def code(text):
    cells.append(nbf.v4.new_code_cell(text))



md("""# Two representations of one partial view

A walkthrough of what `drake_grasp` does with one object seen by the PR2 head camera: the
**cluster** representation (the segmented points alone) and the **database** representation (a
recognised model at its fitted pose) each propose grasps and score the other's, the core combines
them (paper Eq. 1, 5, 6), and the simulated PR2 executes the best one. Runs on the CPU in about a
minute; `tests/test_notebooks.py` executes it.""")
code("""import numpy as np

from drake_grasp.scenario import ObjectPlacement, load_scenario
from drake_grasp.station import look

scenario = load_scenario()
scenario.objects = [ObjectPlacement(model="mug_tall", x=0.66, y=-0.04, yaw=0.5)]
scenario.seed = 0
observation, station, _ = look(scenario)  # the station settles the mug and the PR2's head camera looks
segmentation = observation.segmentation
cluster, table = segmentation.clusters[0], segmentation.table
print(f"{len(observation.points)} cloud points -> {len(segmentation.clusters)} cluster of {cluster.n_points} points")
print("principal box extents (a, b, h) [m]:", np.round(cluster.extents, 3))""")
md("""## The cluster representation

`plan_cluster_grasps` proposes grasps from the points (overhead, side, highest points), advances each
until contact and rejects those that fail a check, with the reason. Its confidences come from the
physics calibration in `models/calibration/cluster.json`.""")
code("""from drake_grasp.planning.cluster import evaluate_on_cluster, plan_cluster_grasps

plan = plan_cluster_grasps(cluster, table)
print(f"{len(plan.grasps)} grasps from {plan.n_candidates} candidates; rejected: {dict(plan.rejections)}")
for g, kind, raw in zip(plan.grasps[:5].X, plan.kinds[:5], plan.raw_scores[:5]):
    print(f"  {kind:10s} raw score {raw:6.1f}  at {np.round(g[:3, 3], 3)}  approach {np.round(g[:3, 0], 2)}")
cluster_grasps = plan.grasps""")
md("""## The database representation

The recognizer fits every model to the cluster; each detection has a calibrated probability of
being right (Fig. 3). The best detection need not be the true model: from one side a mug whose handle
is hidden looks like a vase, which is why the paper trusts no single interpretation. The best
detection's precomputed grasps, moved by its pose, are its proposals; any grasp is scored on it by
regression over those grasps (Eq. 2-3).""")
code("""from drake_grasp.planning import database as database_planner
from drake_grasp.recognition.recognizer import recognize_cluster

detections = recognize_cluster(cluster, table, top=3)
print("the object on the table:", scenario.objects[0].model)
for d in detections:
    print(f"  {d.model:18s} score {1000 * d.score:5.2f} mm   P(correct) {d.probability:.2f}")
best = database_planner.representations(detections, top=1)[0]
print(f"{best.model}: {len(best.proposals)} proposals")""")
md("""## Cross-evaluation

Each representation scores the other's proposals: the cluster evaluates grasps planned on the model
mesh (do they fit the points actually seen?), the model evaluates the cluster's grasps by regression.""")
code("""on_cluster = evaluate_on_cluster(best.proposals.X, cluster, table)
on_model = best.evaluator(cluster_grasps.X)
print(f"model proposals the cluster accepts: {(on_cluster > 0).sum()} of {len(best.proposals)}")
print(f"cluster grasps with model confidence > 0.5: {(on_model > 0.5).sum()} of {len(cluster_grasps)}")""")
md("""## The combination (Eq. 1, 5, 6)

Representation weights come from the detection probabilities; every pooled proposal's confidence is
the weighted sum of the representations' evaluations; grasps below 0.3 are dropped and near-duplicates
merged.""")
code("""from drake_grasp.planning.cluster import cluster_evaluator
from drake_grasp.core import combine, representation_weights

w_cluster, w_detect = representation_weights([best.probability])
result = combine([cluster_grasps, best.proposals], [cluster_evaluator(cluster, table), best.evaluator],
                 [w_cluster, *w_detect], return_components=True)
print(f"weights: cluster {w_cluster:.2f}, {best.model} {w_detect[0]:.2f}")
print(f"{len(result.grasps)} combined grasps; best five (confidence, source, per-representation):")
for i in range(min(5, len(result.grasps))):
    print(f"  {result.grasps.confidence[i]:.2f}  {result.grasps.source[i]:12s} {np.round(result.components[i], 2)}")""")
md("""## Execution

The PR2 tries the combined grasps in decreasing confidence, skipping those the IK filter finds
infeasible against the world it perceived, in hydroelastic physics (the station with these grasps in
place of a planner).""")
code("""from drake_grasp.station import execute_grasps

outcome = execute_grasps(scenario, result.grasps)
attempt = outcome.attempts[0]
print(f"success {outcome.success}, grasp rank {attempt.grasp['rank']} of {len(result.grasps)}, "
      f"lifted {attempt.lift_height:.3f} m" + (f" ({outcome.reason})" if outcome.reason else ""))""")
md("""## The whole station

All of the above is one Drake diagram: `build_station` wires the camera, segmenter, recognizer, planners,
combiner, IK filter, executive and the judge by named ports, and `run_scenario` runs it with the
collaborative planner.""")
code("""from drake_grasp.station import run_scenario

report = run_scenario(scenario, planner="collaborative")
a = report.attempts[0]
print(f"collaborative: {'lifted' if report.success else report.reason}; believed {a.detections[:2]}")
print(sorted(s.get_name() for s in station.diagram.GetSystems())[:12], "...")""")



def build() -> nbf.NotebookNode:
    nb = nbf.v4.new_notebook(cells=cells, metadata={"kernelspec": {"name": "python3", "display_name": "Python 3",
                                                                    "language": "python"}})
    for i, cell in enumerate(nb.cells):
        cell.id = f"cell-{i:02d}"  # fixed ids (nbformat draws random ones), so the file is reproducible
    return nb


PATH = Path(__file__).resolve().parent / "collaborative_walkthrough.ipynb"

if __name__ == "__main__":
    nbf.write(build(), str(PATH))
    print(f"wrote {PATH}")
