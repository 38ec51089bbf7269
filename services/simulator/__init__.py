"""Soft-body laparoscopic cholecystectomy simulator that teaches and scores the Critical View of Safety.

Module map (pure cores first; nothing imports pybullet at import time):

* ``anatomy``    -- procedural, seeded anatomy and its meshes (tetgen FEM gallbladder, our VTK writer);
  the named variants with their teaching points and difficulty (``VARIANTS``)
* ``contact``    -- our tool-tissue contact: tips and shafts push the gallbladder's surface
* ``tissue``     -- connected anatomy: duct, artery and fat skinned to the gallbladder's neck
* ``task_model`` -- Strasberg criteria, steps and errors from scene facts and actions
* ``metrics``    -- motion metrics per hand
* ``scripts``    -- scripted expert / careless / faulty procedures (box-frame tips + inputs)
* ``physics``    -- the pybullet boundary (one client, metres inside, mm outside)
* ``sim``        -- the simulator core: physics + dissection layer + task model, frame by frame
* ``report``     -- session report: JSON, HTML timeline, path plots, PNG screenshots
* ``node``       -- the zenoh node (``on_payload`` for poses and inputs; state and events out)
* ``cli`` / ``input_cli`` -- ``portcas simulator`` and ``portcas input``

Regenerate the reports and screenshots::

    portcas simulator --offline --script expert   --report out/sim/expert_normal
    portcas simulator --offline --script careless --report out/sim/careless_normal
    portcas simulator --offline --script expert --scenario crossing_artery --seed 2 --report out/sim/expert_crossing
    portcas bench sim --json
"""
