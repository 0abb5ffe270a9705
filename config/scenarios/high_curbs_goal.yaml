description: "Narrow walks and high curbs, no route: a planner must reach the safety barrier."
world: narrow_walks
seed: 6
duration_s: 180
crowd: {count: 5}
start: {on_route: false}
goals:
  - text: go to the safety barrier
    target: {class: safety barrier}
  - text: go to the tree
    target: {class: tree}
