description: "25 pedestrians around the campus's narrow walled corridor; the robot goes through it."
world: campus
seed: 11
duration_s: 120
crowd: {count: 25, area: route}
route: {preset: corridor, speed_mps: 0.8}
