"""python -m vidihand.decoder: print the parameter budget of the paper preset and its ablations."""

from vidihand.decoder.model import paper_parameter_count

for switch in (None, "ray_pe", "heatmap_branch", "fusion", "mixed_projection"):
    label = "paper" if switch is None else f"paper, {switch}=False"
    count = paper_parameter_count(**({} if switch is None else {switch: False}))
    print(f"{label:32s} {count:>12,d} parameters ({count / 1e6:.2f} M)")
