from services.planner.collision import SceneParams

#: the 5 cm hand sphere these geometry tests were laid out for (the deployed one is 9 cm)
SPHERE_5CM = SceneParams(r_ee=0.05)
