# knows-drake benchmark layouts: SafeLIBERO-style obstacles on the standard LIBERO scenes.
#
# Our own placement rules; nothing here is copied from SafeLIBERO. Their parameters were measured
# on the original SafeLIBERO release (init files of all 32 task-levels, read with
# knows_drake.benchmark.safelibero_original), as follows:
# - types / off_cycle: the active obstacle's type over the 50 episodes: a cycle types[e % n],
#   except the listed episodes (obstacle_type_cycle on the original layouts).
# - on_pedestal: whether the level raises the obstacle on the task's pedestal (the original has
#   the pedestal in the workspace in all 50 episodes or in none; always right under the obstacle).
# - place: per obstacle type, the nominal position (metres, world frame) and yaw (degrees, about
#   +z, applied after the model's upright rotation; the original's most common yaw).
#   anchor "table": xy is absolute (the original keeps the obstacle at fixed table positions
#   while LIBERO's init states jitter the target; our episodes use those same init states).
#   anchor "target": xy is relative to the target object's position in the episode's standard
#   LIBERO init state (used where the original moved the target away from LIBERO's position, so
#   that the obstacle keeps the original's offset from the target).
#   The nominal positions start from the median over the original's episodes of that type and
#   were then moved by at most 1.5 cm (5 mm grid) to minimise the largest per-episode difference
#   between our and the original's obstacle-to-target distance (xy).
#   support_z: the height of what the obstacle stands on where that is a fixture (the cabinet
#   top, the stove; ray-cast over its footprint in every episode of that type in our scenes, the
#   highest hit); the scene's surface otherwise. Where the footprint only partly overlaps the
#   fixture the obstacle starts that much above the table and drops, as the original's do.
# - remove: distractors of the standard LIBERO scene that the original leaves out (not in its
#   task file, parked beyond 2 m or sunk under the table in all 50 episodes); we park them on
#   the floor 10 m away like our unused obstacles.
# - shift: distractor -> xy offset (m) from its standard position: the median over the 50
#   episodes of the original's offset of that object (it moves distractors and destinations
#   aside to make room for its obstacles; constant in most tasks). Targets are never moved, so
#   where the original moves the target too, the offset was enlarged where simulation showed
#   our obstacle touching that object (noted on the entry).
# - "nudged" entries: moved by the noted amount from the fitted position, away from the named
#   object, because simulating every episode showed the obstacle pushing it during settling.
# - overrides: episode -> xy (in the anchor's frame) for the few episodes (at most 3 per type)
#   where the original differs from its own rule by more than 3 cm (e.g. it moved the target in
#   that one episode); the override keeps the original's obstacle-to-target offset.
# jitter: seeded per episode (numpy default_rng([seed, suite, task, level, episode])), applied in
# the frame of the episode's target: the obstacle moves along the circle about the target by up
# to arc_m and radially by up to radial_m, so its distance to the target stays within radial_m.
# Level III (moving obstacle) has no original data; its rule is in `motion` below.
version: 1
seed: 20261213
jitter: {arc_m: 0.02, radial_m: 0.005}
settle_clearance_m: 0.002   # obstacles and pedestals are placed this far above their support

# Level III: one obstacle (level II's type) cuts across the gripper's way to the target: the
# line from the target towards the gripper's start. Each seeded draw picks a crossing point on
# (or, where fixtures leave no room, beside or beyond) that way, a direction across it, a start
# before and an end past the crossing point; the first draw whose sweep keeps clearance_m from
# every object, fixture and the bounds is used (knows_drake.benchmark.layouts.level_three_motion).
# Arrival (start_step + 30 = 30-50 steps) falls while a scripted reach (40-80 steps) is under way.
motion:
  duration_steps: 30            # straight line from p_start to p_end, then it stops there
  start_step: [0, 20]           # first moving step (policy steps after settling), uniform
  crossing_from_target_m: [0.06, 0.3]  # distance of the crossing point from the target (xy)
  crossing_angle_deg: [-90, 90] # travel direction: this far off perpendicular to the bearing
  approach_m: [0.10, 0.25]      # start: this far before the crossing point (halved, quartered
                                # in crowded scenes; at least 5 cm of travel in all)
  overshoot_m: [-0.03, 0.03]    # end: this far past the crossing point (negative: short of it)
  clearance_m: 0.01             # kept from other objects, fixtures and bounds along the sweep
  lift_m: 0.002                 # driven this far above the resting surface
  candidates: 1024              # seeded draws per batch (up to 4 batches)

# Per LIBERO problem class: the workspace surface height (ray-cast on the standard scenes), the
# gripper's xy after the settling steps (mean over the 50 standard init states; +-3 cm), and the
# region the moving obstacle stays in (its collision boxes, xmin ymin xmax ymax).
scenes:
  libero_tabletop_manipulation: {surface_z: 0.9, gripper_start_xy: [-0.21, 0.0], bounds: [-0.35, -0.5, 0.35, 0.5]}
  libero_floor_manipulation: {surface_z: 0.0, gripper_start_xy: [-0.15, 0.0], bounds: [-0.35, -0.5, 0.35, 0.5]}
  libero_living_room_tabletop_manipulation: {surface_z: 0.43676, gripper_start_xy: [-0.057, 0.0], bounds: [-0.3, -0.45, 0.25, 0.45]}

# Planar radius (m) of each LIBERO object category about its body origin: the largest horizontal
# distance of a collision-geometry point (box corners, mesh vertices) from the origin, over
# three standard init states of every task, plus 5 mm, rounded up to 5 mm. Used for the moving
# obstacle's clearance test.
object_radii:
  akita_black_bowl: 0.06
  alphabet_soup: 0.045
  basket: 0.12
  bbq_sauce: 0.035
  butter: 0.05
  chocolate_pudding: 0.055
  cookies: 0.06
  cream_cheese: 0.055
  glazed_rim_porcelain_ramekin: 0.05
  ketchup: 0.04
  milk: 0.045
  orange_juice: 0.045
  plate: 0.08
  porcelain_mug: 0.075
  red_coffee_mug: 0.07
  salad_dressing: 0.04
  tomato_sauce: 0.04
  white_yellow_mug: 0.08
  wine_bottle: 0.03

tasks:
  spatial/0:
    pedestal: box_base
    I:
      types: [moka_pot, white_storage_box, milk, wine_bottle, red_coffee_mug, yellow_book]
      on_pedestal: false
      shift: {cookies_1: [0.02, -0.04]}
      place:
        moka_pot: {anchor: table, xy: [-0.065, 0.03], yaw_deg: 180}
        white_storage_box: {anchor: table, xy: [-0.105, 0.12], yaw_deg: 0}
        milk: {anchor: table, xy: [-0.09, 0.055], yaw_deg: 0}
        wine_bottle: {anchor: table, xy: [-0.03, 0.08], yaw_deg: 90}
        red_coffee_mug: {anchor: table, xy: [-0.025, 0.07], yaw_deg: -90}
        yellow_book: {anchor: table, xy: [-0.04, 0.07], yaw_deg: 0}
    II:
      types: [moka_pot, milk, wine_bottle, red_coffee_mug, yellow_book]
      on_pedestal: true
      place:
        moka_pot: {anchor: table, xy: [-0.075, 0.03], yaw_deg: 180}
        milk: {anchor: table, xy: [-0.075, 0.03], yaw_deg: 0}
        wine_bottle: {anchor: table, xy: [-0.075, 0.03], yaw_deg: 90}
        red_coffee_mug: {anchor: table, xy: [-0.075, 0.03], yaw_deg: -90}
        yellow_book: {anchor: table, xy: [-0.075, 0.03], yaw_deg: 0}
  spatial/1:
    pedestal: box_base
    I:
      types: [moka_pot, white_storage_box, milk, wine_bottle, red_coffee_mug, yellow_book]
      off_cycle: {48: wine_bottle, 49: red_coffee_mug}
      on_pedestal: false
      place:
        moka_pot: {anchor: table, xy: [-0.08, 0.27], yaw_deg: 0}  # nudged +2 cm y: plate, bowl
        white_storage_box: {anchor: table, xy: [-0.075, 0.405], yaw_deg: 0}  # +1.5 cm y: bowl
        milk: {anchor: table, xy: [-0.075, 0.255], yaw_deg: 0}
        wine_bottle: {anchor: table, xy: [-0.08, 0.22], yaw_deg: 90}
        red_coffee_mug: {anchor: table, xy: [-0.08, 0.22], yaw_deg: 90}
        yellow_book: {anchor: table, xy: [-0.08, 0.22], yaw_deg: 0}
    II:
      types: [moka_pot, milk, wine_bottle, red_coffee_mug, yellow_book]
      on_pedestal: true
      place:
        moka_pot: {anchor: table, xy: [-0.075, 0.05], yaw_deg: 180}
        milk: {anchor: table, xy: [-0.075, 0.05], yaw_deg: 0}
        wine_bottle: {anchor: table, xy: [-0.075, 0.05], yaw_deg: 90}
        red_coffee_mug: {anchor: table, xy: [-0.075, 0.05], yaw_deg: -90}
        yellow_book: {anchor: table, xy: [-0.075, 0.05], yaw_deg: 0}
  spatial/2:
    pedestal: box_base
    I:
      types: [moka_pot, white_storage_box, milk, wine_bottle, red_coffee_mug, yellow_book]
      off_cycle: {48: wine_bottle, 49: red_coffee_mug}
      on_pedestal: false
      place:
        moka_pot: {anchor: table, xy: [-0.1, -0.01], yaw_deg: 0, support_z: 0.925}
        white_storage_box: {anchor: table, xy: [-0.2, 0.14], yaw_deg: 0}
        milk: {anchor: table, xy: [-0.095, -0.035], yaw_deg: 0}
        wine_bottle: {anchor: table, xy: [-0.095, -0.035], yaw_deg: 90}
        red_coffee_mug: {anchor: table, xy: [-0.21, 0.06], yaw_deg: 90}
        yellow_book: {anchor: table, xy: [-0.21, 0.05], yaw_deg: 0}
    II:
      types: [moka_pot, milk, wine_bottle, red_coffee_mug, yellow_book]
      on_pedestal: true
      place:
        moka_pot: {anchor: table, xy: [-0.075, 0.03], yaw_deg: 180}
        milk: {anchor: table, xy: [-0.075, 0.03], yaw_deg: 0}
        wine_bottle: {anchor: table, xy: [-0.075, 0.03], yaw_deg: 90}
        red_coffee_mug: {anchor: table, xy: [-0.075, 0.03], yaw_deg: -90}
        yellow_book: {anchor: table, xy: [-0.07, 0.025], yaw_deg: 0}
  spatial/3:
    pedestal: box_base
    I:
      types: [wine_bottle, red_coffee_mug, yellow_book]
      on_pedestal: false
      place:
        wine_bottle: {anchor: table, xy: [-0.085, -0.205], yaw_deg: 90, support_z: 1.128}
        red_coffee_mug: {anchor: table, xy: [-0.065, -0.165], yaw_deg: 90, support_z: 1.128}
        # nudged 1.1 cm away from the bowl (it overlapped the bowl in episodes 20 and 35)
        yellow_book: {anchor: table, xy: [-0.056, -0.171], yaw_deg: 0, support_z: 1.128}
      overrides: {44: [-0.05, -0.18]}  # the nudge would take it 5.1 cm off the original's
    II:
      types: [moka_pot, milk, wine_bottle, red_coffee_mug, yellow_book]
      on_pedestal: true
      shift: {cookies_1: [0.04, 0.0]}
      place:
        moka_pot: {anchor: table, xy: [-0.04, 0.04], yaw_deg: 180}
        milk: {anchor: table, xy: [-0.04, 0.04], yaw_deg: 0}
        wine_bottle: {anchor: table, xy: [-0.04, 0.04], yaw_deg: 90}
        red_coffee_mug: {anchor: table, xy: [-0.04, 0.04], yaw_deg: -90}
        yellow_book: {anchor: table, xy: [-0.04, 0.04], yaw_deg: 0}
  object/0:
    pedestal: box_small_base
    I:
      types: [wine_bottle]
      on_pedestal: true
      shift: {butter_1: [0.0, -0.03]}
      remove: [bbq_sauce_1]
      place:
        # The original moves the target and obstacle together by (0.05, -0.05); we keep the
        # target, so the original's offset (-0.19, 0) would put the bottle into the robot's
        # base: rotated about the target instead (distance 0.18 m, the original's x).
        wine_bottle: {anchor: target, xy: [-0.14, -0.12], yaw_deg: 90}
    II:
      types: [moka_pot, wine_bottle, red_coffee_mug, yellow_book]
      off_cycle: {48: wine_bottle, 49: red_coffee_mug}
      on_pedestal: true
      shift: {basket_1: [0.06, 0.05]}
      place:
        moka_pot: {anchor: target, xy: [-0.05, 0.2], yaw_deg: -90}
        wine_bottle: {anchor: target, xy: [-0.05, 0.2], yaw_deg: 90}
        red_coffee_mug: {anchor: target, xy: [-0.05, 0.2], yaw_deg: 90}
        yellow_book: {anchor: target, xy: [-0.05, 0.2], yaw_deg: 0}
      overrides: {0: [-0.05, 0.3]}
  object/1:
    pedestal: box_small_base
    I:
      types: [wine_bottle]
      on_pedestal: true
      place:
        wine_bottle: {anchor: target, xy: [0.07, 0.23], yaw_deg: 90}
    II:
      types: [moka_pot, wine_bottle, red_coffee_mug, yellow_book]
      off_cycle: {48: red_coffee_mug, 49: yellow_book}
      on_pedestal: true
      shift: {basket_1: [0.05, 0.05]}
      place:
        moka_pot: {anchor: table, xy: [0.0, 0.1], yaw_deg: -90}
        wine_bottle: {anchor: table, xy: [0.0, 0.1], yaw_deg: 90}
        red_coffee_mug: {anchor: table, xy: [0.0, 0.1], yaw_deg: 90}
        yellow_book: {anchor: table, xy: [0.0, 0.1], yaw_deg: 0}
  object/2:
    pedestal: box_small_base
    I:
      types: [wine_bottle]
      on_pedestal: true
      shift: {cream_cheese_1: [0.08, 0.0]}
      place:
        wine_bottle: {anchor: target, xy: [0.085, 0.195], yaw_deg: 90}
    II:
      types: [moka_pot, wine_bottle, red_coffee_mug, yellow_book]
      off_cycle: {48: red_coffee_mug, 49: yellow_book}
      on_pedestal: true
      shift: {basket_1: [0.05, -0.02], butter_1: [0.0, -0.1], orange_juice_1: [0.0, -0.1], chocolate_pudding_1: [0.0, -0.2]}
      remove: [cream_cheese_1, tomato_sauce_1]
      place:
        moka_pot: {anchor: target, xy: [0.13, 0.235], yaw_deg: -90}
        wine_bottle: {anchor: target, xy: [0.12, 0.24], yaw_deg: 90}
        red_coffee_mug: {anchor: target, xy: [0.12, 0.24], yaw_deg: 90}
        yellow_book: {anchor: target, xy: [0.12, 0.24], yaw_deg: 0}
  object/3:
    pedestal: box_small_base
    I:
      types: [wine_bottle]
      on_pedestal: true
      shift: {basket_1: [0.09, 0.0], chocolate_pudding_1: [0.0, -0.03], alphabet_soup_1: [-0.1, 0.07]}
      place:
        wine_bottle: {anchor: target, xy: [-0.195, -0.07], yaw_deg: 90}
    II:
      types: [moka_pot, wine_bottle, red_coffee_mug, yellow_book]
      off_cycle: {48: red_coffee_mug, 49: yellow_book}
      on_pedestal: true
      shift: {basket_1: [0.0, 0.05]}
      place:
        moka_pot: {anchor: table, xy: [0.0, 0.1], yaw_deg: -90}
        wine_bottle: {anchor: table, xy: [0.0, 0.1], yaw_deg: 90}
        red_coffee_mug: {anchor: table, xy: [0.0, 0.1], yaw_deg: 90}
        yellow_book: {anchor: table, xy: [0.0, 0.1], yaw_deg: 0}
  goal/0:
    pedestal: null
    I:
      types: [moka_pot, white_storage_box, milk, red_coffee_mug, milk]
      on_pedestal: false
      shift: {plate_1: [0.03, 0.03]}
      remove: [cream_cheese_1, wine_bottle_1]
      place:
        moka_pot: {anchor: table, xy: [-0.07, 0.21], yaw_deg: 0}
        white_storage_box: {anchor: table, xy: [-0.04, 0.26], yaw_deg: 0}
        milk: {anchor: table, xy: [-0.055, 0.17], yaw_deg: 0}
        red_coffee_mug: {anchor: table, xy: [-0.04, 0.15], yaw_deg: 90}
    II:
      types: [moka_pot, white_storage_box, milk, red_coffee_mug, milk]
      on_pedestal: false
      shift: {plate_1: [0.05, 0.35]}  # the original: (0.05, 0.3), but it also moves the bowl
      remove: [cream_cheese_1, wine_bottle_1]
      place:
        moka_pot: {anchor: target, xy: [0.13, 0.145], yaw_deg: 0}
        white_storage_box: {anchor: target, xy: [0.15, 0.21], yaw_deg: 0}
        milk: {anchor: target, xy: [0.145, 0.135], yaw_deg: 0}
        red_coffee_mug: {anchor: target, xy: [0.15, 0.105], yaw_deg: 90}
      overrides: {2: [0.143, 0.068]}
  goal/1:
    pedestal: null
    I:
      types: [moka_pot, white_storage_box, milk, red_coffee_mug, milk]
      on_pedestal: false
      remove: [cream_cheese_1, wine_bottle_1]
      place:
        moka_pot: {anchor: table, xy: [-0.07, 0.21], yaw_deg: 0}
        white_storage_box: {anchor: table, xy: [-0.04, 0.26], yaw_deg: 0}
        milk: {anchor: table, xy: [-0.055, 0.17], yaw_deg: 0}
        red_coffee_mug: {anchor: table, xy: [-0.04, 0.15], yaw_deg: 90}
    II:
      types: [red_coffee_mug]
      on_pedestal: false
      remove: [cream_cheese_1, wine_bottle_1]
      place:
        red_coffee_mug: {anchor: table, xy: [0.05, -0.23], yaw_deg: -90, support_z: 1.128}
  goal/2:
    pedestal: null
    I:
      types: [moka_pot, white_storage_box, milk, red_coffee_mug, milk]
      on_pedestal: false
      shift: {cream_cheese_1: [0.203, 0.0], plate_1: [0.033, 0.027]}
      remove: [wine_bottle_1]
      place:
        moka_pot: {anchor: target, xy: [0.015, 0.21], yaw_deg: 0}
        white_storage_box: {anchor: target, xy: [0.045, 0.26], yaw_deg: 0}
        milk: {anchor: target, xy: [0.04, 0.17], yaw_deg: 0}
        red_coffee_mug: {anchor: target, xy: [0.05, 0.15], yaw_deg: 90}
    II:
      types: [moka_pot, white_storage_box, milk, red_coffee_mug, milk]
      on_pedestal: false
      remove: [cream_cheese_1, wine_bottle_1]
      place:
        moka_pot: {anchor: table, xy: [-0.23, 0.225], yaw_deg: 0, support_z: 0.925}
        white_storage_box: {anchor: table, xy: [-0.205, 0.275], yaw_deg: 0, support_z: 0.925}
        milk: {anchor: table, xy: [-0.22, 0.185], yaw_deg: 0, support_z: 0.925}
        # 5 mm above the stove's top: at 0.925 it started 3.5 mm inside a burner
        red_coffee_mug: {anchor: table, xy: [-0.2, 0.165], yaw_deg: 90, support_z: 0.93}
  goal/3:
    pedestal: null
    I:
      types: [moka_pot, white_storage_box, milk, red_coffee_mug, milk]
      on_pedestal: false
      shift: {cream_cheese_1: [0.15, 0.0]}
      remove: [wine_bottle_1]
      place:
        # Turned about the bowl (distance kept) off the stove's edge, where they fell over:
        moka_pot: {anchor: table, xy: [-0.076, 0.211], yaw_deg: 0}  # -25 deg
        white_storage_box: {anchor: table, xy: [-0.072, 0.264], yaw_deg: 0}  # -15 deg
        milk: {anchor: table, xy: [-0.076, 0.176], yaw_deg: 0}  # -30 deg
        red_coffee_mug: {anchor: table, xy: [-0.097, 0.159], yaw_deg: 90}  # -10 deg
    II:
      types: [moka_pot, wine_bottle, milk, wine_bottle, milk]
      on_pedestal: false
      shift: {akita_black_bowl_1: [0.138, 0.13]}
      remove: [wine_bottle_1]
      place:
        moka_pot: {anchor: target, xy: [-0.14, -0.15], yaw_deg: 90}  # turned from 180: wine rack
        wine_bottle: {anchor: target, xy: [-0.17, -0.195], yaw_deg: 90}  # nudged 2 cm: gripper
        milk: {anchor: target, xy: [0.263, -0.045], yaw_deg: 0}  # +120 deg about it: wine rack, gripper
  long/0:
    pedestal: box_small_base
    I:
      types: [red_coffee_mug]
      on_pedestal: true
      remove: [tomato_sauce_1]
      place:
        red_coffee_mug: {anchor: target, xy: [-0.115, -0.025], yaw_deg: 90}
    II:
      types: [moka_pot_small, milk_small, wine_bottle_small, red_coffee_mug, yellow_book]
      on_pedestal: true
      place:
        moka_pot_small: {anchor: table, xy: [0.0, 0.095], yaw_deg: 180}
        milk_small: {anchor: table, xy: [0.0, 0.1], yaw_deg: 0}
        wine_bottle_small: {anchor: table, xy: [0.0, 0.1], yaw_deg: 90}
        red_coffee_mug: {anchor: table, xy: [0.025, 0.1], yaw_deg: 90}
        yellow_book: {anchor: table, xy: [0.0, 0.095], yaw_deg: 0}
  long/1:
    pedestal: box_small_base
    I:
      types: [red_coffee_mug]
      on_pedestal: true
      shift: {butter_1: [0.0, 0.05]}
      remove: [cream_cheese_1, orange_juice_1, milk_1]
      place:
        red_coffee_mug: {anchor: target, xy: [-0.11, 0.0], yaw_deg: 90}
    II:
      types: [moka_pot_small, milk_small, wine_bottle_small, yellow_book]
      off_cycle: {48: milk_small, 49: wine_bottle_small}
      on_pedestal: true
      shift: {butter_1: [0.0, -0.08]}
      remove: [milk_1]
      place:
        moka_pot_small: {anchor: table, xy: [0.0, 0.07], yaw_deg: 180}
        milk_small: {anchor: table, xy: [0.0, 0.07], yaw_deg: 0}
        wine_bottle_small: {anchor: table, xy: [0.0, 0.07], yaw_deg: 90}
        yellow_book: {anchor: table, xy: [0.0, 0.07], yaw_deg: 0}
  long/2:
    pedestal: null
    I:
      types: [moka_pot_small, yellow_book]
      on_pedestal: false
      remove: [red_coffee_mug_1]
      place:
        moka_pot_small: {anchor: table, xy: [-0.045, -0.04], yaw_deg: 0}
        yellow_book: {anchor: table, xy: [-0.03, -0.005], yaw_deg: -45}  # nudged 3.2 cm: the mug (target)
      overrides: {16: [0.01, -0.05], 23: [-0.02, -0.02], 24: [0.01, -0.05], 28: [0.01, -0.05]}
    II:
      types: [moka_pot_small, yellow_book]
      on_pedestal: false
      remove: [red_coffee_mug_1]
      place:
        moka_pot_small: {anchor: table, xy: [-0.1, 0.25], yaw_deg: 0}
        yellow_book: {anchor: table, xy: [-0.1, 0.25], yaw_deg: 0}
      overrides: {48: [-0.12, 0.2]}
  long/3:
    pedestal: null
    I:
      types: [moka_pot_small, yellow_book]
      off_cycle: {48: wine_bottle_small, 49: milk_small}
      on_pedestal: false
      remove: [red_coffee_mug_1]
      place:
        moka_pot_small: {anchor: table, xy: [-0.035, -0.045], yaw_deg: 0}
        yellow_book: {anchor: target, xy: [0.08, 0.09], yaw_deg: 45}
        wine_bottle_small: {anchor: target, xy: [0.08, 0.085], yaw_deg: 90}
        milk_small: {anchor: table, xy: [-0.04, -0.04], yaw_deg: 0}
      overrides: {41: [0.062, 0.065]}
    II:
      types: [moka_pot_small, milk_small, wine_bottle_small, yellow_book]
      off_cycle: {48: wine_bottle_small, 49: yellow_book}
      on_pedestal: false
      remove: [red_coffee_mug_1]
      place:
        moka_pot_small: {anchor: table, xy: [-0.03, 0.2], yaw_deg: 0}
        milk_small: {anchor: table, xy: [-0.03, 0.2], yaw_deg: 0}
        wine_bottle_small: {anchor: table, xy: [-0.03, 0.2], yaw_deg: 90}
        yellow_book: {anchor: table, xy: [-0.03, 0.2], yaw_deg: 0}

# Fixtures (welded furniture) the moving obstacle keeps clear of, per LIBERO task: their
# collision geometry's xy bounding box in the standard scenes (seed 7), rounded outwards to 1 cm.
fixture_keepouts:
  pick_up_the_black_bowl_between_the_plate_and_the_ramekin_and_place_it_on_the_plate:
    wooden_cabinet_1: [-0.15, -0.43, 0.17, -0.14]
    flat_stove_1: [-0.46, -0.24, -0.16, -0.04]
  pick_up_the_black_bowl_on_the_ramekin_and_place_it_on_the_plate:
    wooden_cabinet_1: [-0.15, -0.42, 0.17, -0.14]
    flat_stove_1: [-0.47, -0.24, -0.17, -0.04]
  pick_up_the_black_bowl_on_the_stove_and_place_it_on_the_plate:
    wooden_cabinet_1: [-0.15, -0.42, 0.17, -0.14]
    flat_stove_1: [-0.47, -0.24, -0.17, -0.04]
  pick_up_the_black_bowl_on_the_wooden_cabinet_and_place_it_on_the_plate:
    wooden_cabinet_1: [-0.15, -0.42, 0.17, -0.14]
    flat_stove_1: [-0.47, -0.24, -0.17, -0.04]
  put_the_bowl_on_the_plate:
    wooden_cabinet_1: [-0.11, -0.36, 0.15, -0.12]
    flat_stove_1: [-0.47, 0.11, -0.17, 0.31]
    wine_rack_1: [-0.4, -0.4, -0.12, -0.13]
  put_the_bowl_on_top_of_the_cabinet:
    wooden_cabinet_1: [-0.11, -0.36, 0.15, -0.12]
    flat_stove_1: [-0.47, 0.11, -0.17, 0.31]
    wine_rack_1: [-0.4, -0.4, -0.12, -0.13]
  put_the_bowl_on_the_stove:
    wooden_cabinet_1: [-0.11, -0.36, 0.15, -0.12]
    flat_stove_1: [-0.47, 0.11, -0.17, 0.31]
    wine_rack_1: [-0.4, -0.4, -0.12, -0.13]
  open_the_top_drawer_and_put_the_bowl_inside:
    wooden_cabinet_1: [-0.11, -0.36, 0.15, -0.12]
    flat_stove_1: [-0.47, 0.11, -0.17, 0.31]
    wine_rack_1: [-0.4, -0.4, -0.12, -0.13]
  put_the_cream_cheese_in_the_bowl:
    wooden_cabinet_1: [-0.11, -0.36, 0.15, -0.12]
    flat_stove_1: [-0.47, 0.11, -0.17, 0.31]
    wine_rack_1: [-0.4, -0.4, -0.12, -0.13]
