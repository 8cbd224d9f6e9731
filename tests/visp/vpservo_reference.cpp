// ViSP's vpServo as the reference of vservo's law (tests/test_visp.py).
//
// Reads problems from stdin and prints, for each frame, the velocity ViSP computes, one line of
// six numbers (%.17g). A problem is
//   <interaction: current|desired|mean> <lambda> <mu (< 0: computeControlLaw())>
//   <six 0/1 camera degrees of freedom> <frames> <points>
// followed, for each frame, by its time t (s) and <points> lines "x y Z xd yd Zd" (normalised
// image coordinates and depths of the current and desired points). The task is
// EYEINHAND_CAMERA with PSEUDO_INVERSE; a new vpServo serves each problem, so that task
// sequencing's e(0) is the problem's first frame.
#include <visp3/core/vpColVector.h>
#include <visp3/vs/vpAdaptiveGain.h>
#include <visp3/vs/vpServo.h>
#include <visp3/visual_features/vpFeaturePoint.h>

#include <cstdio>
#include <iostream>
#include <string>
#include <vector>

int main()
{
  std::string kind;
  while (std::cin >> kind) {
    if (kind == "gain") {  // gain <lambda0> <lambda_inf> <slope0> <x>: vpAdaptiveGain's value
      double l0, linf, slope, x;
      std::cin >> l0 >> linf >> slope >> x;
      vpAdaptiveGain gain(l0, linf, slope);
      std::printf("%.17g\n", gain.value(x));
      continue;
    }
    double lambda, mu;
    int dof[6], frames, n;
    std::cin >> lambda >> mu;
    for (int &d : dof)
      std::cin >> d;
    std::cin >> frames >> n;
    if (!std::cin)
      return 2;
    vpServo task;
    task.setServo(vpServo::EYEINHAND_CAMERA);
    vpServo::vpServoIteractionMatrixType at =
        kind == "current" ? vpServo::CURRENT : kind == "mean" ? vpServo::MEAN : vpServo::DESIRED;
    task.setInteractionMatrixType(at, vpServo::PSEUDO_INVERSE);
    task.setLambda(lambda);
    if (mu >= 0)
      task.setMu(mu);
    vpColVector camera_dof(6);
    bool all = true;
    for (int i = 0; i < 6; i++) {
      camera_dof[i] = dof[i];
      all = all && dof[i] == 1;
    }
    if (!all)
      task.setCameraDoF(camera_dof);
    std::vector<vpFeaturePoint> p(n), pd(n);
    for (int i = 0; i < n; i++)
      task.addFeature(p[i], pd[i]);
    for (int f = 0; f < frames; f++) {
      double t;
      std::cin >> t;
      for (int i = 0; i < n; i++) {
        double x, y, z, xd, yd, zd;
        std::cin >> x >> y >> z >> xd >> yd >> zd;
        p[i].buildFrom(x, y, z);
        pd[i].buildFrom(xd, yd, zd);
      }
      if (!std::cin)
        return 2;
      vpColVector v = mu >= 0 ? task.computeControlLaw(t) : task.computeControlLaw();
      for (unsigned int i = 0; i < v.size(); i++)
        std::printf(i ? " %.17g" : "%.17g", v[i]);
      std::printf("\n");
    }
  }
  return 0;
}
