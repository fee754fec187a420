# Lift the gallbladder with the forceps and look whether its boundary is gone.
#
# A sac cut free still lies on the liver, its edge beside it: from the image alone it is not
# told from an attached one (twin seed 12: 144 boundary points with every attachment cut but
# the neck's, and the rounds went on to their cap with the gallbladder free). As a surgeon does,
# lift it and look: a free edge comes off the liver and the boundary goes (the dissection's
# `until: separated` then sees it gone); an attached one stays, and the forceps goes back down
# for the next round. The hook is backed off first, clear of the rising tissue.
name: lift_and_look
version: 1
description: Back the hook off, lift the gallbladder 10 mm, look; lower it again if still attached.

root:
  sequence:
    name: lift_and_look
    children:
      - timeout:
          duration: 10 s
          child:
            skill: retract
            name: hook_clear_for_look
            params: {arm: psm1, distance: 3 mm, along: "-z", speed: 5 mm/s}
      - timeout:
          duration: 10 s
          child:
            skill: retract
            name: lift_to_look
            params: {arm: psm2, distance: 10 mm, along: "+x", speed: 5 mm/s}
      # Only once lifted: lowered again when the boundary is still there.
      - selector:
          name: free_or_lower
          memory: true
          children:
            - sequence:
                name: lifted_free
                children:
                  - skill: wait              # the sac settles (or drapes) once lifted
                    name: let_it_settle
                    params: {duration: 0.5 s}
                  - timeout:
                      duration: 3 s
                      child:
                        skill: wait_for_scene
                        name: look_lifted
                        params: {max_age: 300 ms, min_points: 0, new: true}
                  - condition: separated
                    name: boundary_gone_lifted
                    params: {min_points: 5, frames: 1}
            - timeout:
                duration: 10 s
                child:
                  skill: retract
                  name: lower_again
                  params: {arm: psm2, distance: 10 mm, along: "-x", speed: 5 mm/s}
