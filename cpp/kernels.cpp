// virtualskin._kernels: batched Pinocchio kernels over samples, split over std::threads.
//
// One translation unit on purpose (compile time adds to every install). Each kernel runs the
// same Pinocchio C++ calls per sample as the Python reference loop of
// virtualskin/pipeline/dynamics.py (the algorithms themselves come from libpinocchio's
// explicit template instantiations), writes into arrays the caller allocated (C order), and
// releases the GIL. A thread owns its own pinocchio::Data and takes blocks of samples in turn.
#include <nanobind/nanobind.h>
#include <nanobind/ndarray.h>

#include <pinocchio/algorithm/crba.hpp>
#include <pinocchio/algorithm/frames.hpp>
#include <pinocchio/algorithm/jacobian.hpp>
#include <pinocchio/algorithm/kinematics.hpp>
#include <pinocchio/algorithm/rnea.hpp>
#include <pinocchio/multibody/data.hpp>
#include <pinocchio/multibody/model.hpp>
#include <pinocchio/serialization/model.hpp>

#include <boost/archive/binary_iarchive.hpp>

#include <algorithm>
#include <array>
#include <atomic>
#include <cstring>
#include <cstdint>
#include <exception>
#include <sstream>
#include <stdexcept>
#include <string>
#include <thread>
#include <vector>

namespace nb = nanobind;

namespace {

using Model = pinocchio::Model;
using Data = pinocchio::Data;
using RowMajor6x = Eigen::Matrix<double, 6, Eigen::Dynamic, Eigen::RowMajor>;
using RowMajor4 = Eigen::Matrix<double, 4, 4, Eigen::RowMajor>;
using RowMajor3 = Eigen::Matrix<double, 3, 3, Eigen::RowMajor>;
// the argument types of libpinocchio's explicit instantiations: calls with exactly these
// types link to the library's compiled algorithms instead of instantiating them here
using ConstVector = Eigen::Ref<const Eigen::VectorXd>;
using Matrix6x = pinocchio::Data::Matrix6x;

// C-ordered float64 arrays of any shape (shapes are checked by hand below).
using Array = nb::ndarray<double, nb::c_contig, nb::device::cpu>;
using ConstArray = nb::ndarray<const double, nb::c_contig, nb::device::cpu>;
using Index = nb::ndarray<const std::int64_t, nb::ndim<1>, nb::c_contig, nb::device::cpu>;

void expect_shape(const char* name, std::size_t ndim, const std::size_t* shape,
                  std::initializer_list<std::size_t> want) {
  bool ok = ndim == want.size();
  std::size_t i = 0;
  for (std::size_t w : want) {
    ok = ok && shape[i] == w;
    ++i;
  }
  if (!ok) {
    std::ostringstream msg;
    msg << name << ": shape (";
    for (std::size_t k = 0; k < ndim; ++k) msg << (k ? ", " : "") << shape[k];
    msg << "), expected (";
    i = 0;
    for (std::size_t w : want) msg << (i++ ? ", " : "") << w;
    msg << ")";
    throw std::invalid_argument(msg.str());
  }
}

template <typename A>
void expect(const char* name, const A& a, std::initializer_list<std::size_t> want) {
  std::vector<std::size_t> shape(a.ndim());
  for (std::size_t k = 0; k < a.ndim(); ++k) shape[k] = a.shape(k);
  expect_shape(name, a.ndim(), shape.data(), want);
}

// Run body(data, begin, end) over [0, n) on `threads` workers, each with its own Data. The
// samples come in blocks that the workers take one after another from a shared counter, so
// a faster (or less busy) core takes more of them instead of every worker waiting for the
// slowest one's fixed share. A sample's result does not depend on its block or worker. The
// first exception of any worker is rethrown here (the others stop taking blocks).
template <typename Body>
void over_samples(const Model& model, std::size_t n, int threads, Body body) {
  std::size_t workers = static_cast<std::size_t>(std::max(1, threads));
  workers = std::max<std::size_t>(1, std::min(workers, n));
  if (workers == 1) {
    Data data(model);
    nb::gil_scoped_release release;
    body(data, 0, n);
    return;
  }
  // about 32 blocks per worker, between 8 and 256 samples each
  const std::size_t block = std::clamp<std::size_t>(n / (32 * workers), 8, 256);
  std::atomic<std::size_t> next{0};
  std::atomic<bool> failed{false};
  std::vector<std::exception_ptr> errors(workers);
  auto run = [&](std::size_t w) {
    try {
      Data data(model);
      while (!failed.load(std::memory_order_relaxed)) {
        const std::size_t begin = next.fetch_add(block, std::memory_order_relaxed);
        if (begin >= n) break;
        body(data, begin, std::min(n, begin + block));
      }
    } catch (...) {
      errors[w] = std::current_exception();
      failed.store(true, std::memory_order_relaxed);
    }
  };
  {
    nb::gil_scoped_release release;
    std::vector<std::thread> pool;
    for (std::size_t w = 1; w < workers; ++w) pool.emplace_back(run, w);
    run(0);
    for (auto& t : pool) t.join();
  }
  for (auto& e : errors)
    if (e) std::rethrow_exception(e);
}

// The joint types whose forward-kinematics steps kernels.cpp runs itself (the free flyer and
// the revolute joints of the robots here); instantiating the steps for every joint type of
// Pinocchio's variant would double the compile time.
using JointFreeFlyer = pinocchio::JointModelFreeFlyerTpl<double, 0>;
using JointRX = pinocchio::JointModelRevoluteTpl<double, 0, 0>;
using JointRY = pinocchio::JointModelRevoluteTpl<double, 0, 1>;
using JointRZ = pinocchio::JointModelRevoluteTpl<double, 0, 2>;
using JointRevoluteUnaligned = pinocchio::JointModelRevoluteUnalignedTpl<double, 0>;

template <typename JointType>
bool is_joint(const pinocchio::JointModel& jmodel) {
  return boost::get<JointType>(&jmodel.toVariant()) != nullptr;
}

bool of_known_joints(const Model& model) {
  for (pinocchio::JointIndex j = 1; j < static_cast<pinocchio::JointIndex>(model.njoints); ++j) {
    const pinocchio::JointModel& jm = model.joints[j];
    if (!(is_joint<JointFreeFlyer>(jm) || is_joint<JointRX>(jm) || is_joint<JointRY>(jm) ||
          is_joint<JointRZ>(jm) || is_joint<JointRevoluteUnaligned>(jm)))
      return false;
  }
  return true;
}

// Step::algo (a Pinocchio visitor step) on the joint when it is a JointType.
template <typename Step, typename JointType, typename... Args>
bool step_as(const pinocchio::JointModel& jmodel, pinocchio::JointData& jdata,
             const Model& model, Data& data, const Args&... args) {
  const JointType* jm = boost::get<JointType>(&jmodel.toVariant());
  if (jm == nullptr) return false;
  Step::algo(*jm, boost::get<typename JointType::JointDataDerived>(jdata.toVariant()), model,
             data, args...);
  return true;
}

// Step::algo on a joint of the types above (of_known_joints), as Step::run would dispatch it.
template <typename Step, typename... Args>
void step(const pinocchio::JointModel& jmodel, pinocchio::JointData& jdata, const Model& model,
          Data& data, const Args&... args) {
  step_as<Step, JointRY>(jmodel, jdata, model, data, args...) ||
      step_as<Step, JointRX>(jmodel, jdata, model, data, args...) ||
      step_as<Step, JointRZ>(jmodel, jdata, model, data, args...) ||
      step_as<Step, JointFreeFlyer>(jmodel, jdata, model, data, args...) ||
      step_as<Step, JointRevoluteUnaligned>(jmodel, jdata, model, data, args...);
}

class KernelModel {
 public:
  explicit KernelModel(nb::bytes serialized) {
    std::istringstream stream(std::string(serialized.c_str(), serialized.size()),
                              std::ios::binary);
    boost::archive::binary_iarchive archive(stream);
    archive >> model_;
  }

  int nq() const { return model_.nq; }
  int nv() const { return model_.nv; }
  int njoints() const { return model_.njoints; }
  int nframes() const { return model_.nframes; }

  // Per sample: forwardKinematics(q, v, 0), computeJointJacobians, per frame
  // updateFramePlacement / getFrameJacobian / getFrameAcceleration (LOCAL), the placements
  // data.oMi of the joints `joint_ids` (their rotations and translations), optionally crba.
  // The frame Jacobian is getFrameJacobian's own sequence written straight into the
  // row-major output: zeros, then oMf.actInv of each data.J column that supports the frame
  // (the columns translateJointJacobian visits; a model with mimic joints calls
  // getFrameJacobian itself). crba fills the upper triangle; the strict lower one is
  // mirrored from it here, so `mass` holds exactly what symmetrized_from_upper makes of it
  // (M[i, j] = upper(min, max), bit for bit). A symmetric matrix reads the same in row and
  // column order: one contiguous copy.
  void frame_terms(ConstArray q, ConstArray v, Index frame_ids, Index joint_ids, Array jacobian,
                   Array drift, Array R_world_frame, Array p_world_frame, Array J_world,
                   Array R_world_joint, Array p_world_joint, nb::object mass_obj,
                   int threads) const {
    const std::size_t n = q.shape(0), nf = frame_ids.shape(0), nl = joint_ids.shape(0);
    const std::size_t nq = model_.nq, nv = model_.nv;
    expect("q", q, {n, nq});
    expect("v", v, {n, nv});
    expect("jacobian", jacobian, {n, nf, 6, nv});
    expect("drift", drift, {n, nf, 6});
    expect("R_world_frame", R_world_frame, {n, nf, 3, 3});
    expect("p_world_frame", p_world_frame, {n, nf, 3});
    expect("J_world", J_world, {n, 6, nv});
    expect("R_world_joint", R_world_joint, {n, nl, 3, 3});
    expect("p_world_joint", p_world_joint, {n, nl, 3});
    const bool with_mass = !mass_obj.is_none();
    Array mass;
    if (with_mass) {
      mass = nb::cast<Array>(mass_obj);
      expect("mass", mass, {n, nv, nv});
    }
    const std::vector<pinocchio::FrameIndex> frames = frame_indices(frame_ids);
    const std::vector<pinocchio::JointIndex> joints = joint_indices(joint_ids);
    const std::vector<std::vector<std::array<int, 2>>> support = frame_support(frames);
    // the joints whose velocity and acceleration the frames' drifts need: theirs and their
    // ancestors'; every other joint gets its placement only
    std::vector<char> moving(static_cast<std::size_t>(model_.njoints), 0);
    for (const pinocchio::FrameIndex f : frames)
      for (pinocchio::JointIndex j = model_.frames[f].parentJoint; j > 0; j = model_.parents[j])
        moving[j] = 1;
    const bool by_joint = of_known_joints(model_);
    using Placement = pinocchio::impl::ForwardKinematicZeroStep<
        double, 0, pinocchio::JointCollectionDefaultTpl, ConstVector>;
    using Motion = pinocchio::impl::ForwardKinematicSecondStep<
        double, 0, pinocchio::JointCollectionDefaultTpl, ConstVector, ConstVector, ConstVector>;
    const double* qp = q.data();
    const double* vp = v.data();
    double* Jp = jacobian.data();
    double* dp = drift.data();
    double* Rfp = R_world_frame.data();
    double* pfp = p_world_frame.data();
    double* Jwp = J_world.data();
    double* Rjp = R_world_joint.data();
    double* pjp = p_world_joint.data();
    double* Mp = with_mass ? mass.data() : nullptr;
    using ConstColumn = Matrix6x::ConstColXpr;
    over_samples(model_, n, threads, [&](Data& data, std::size_t begin, std::size_t end) {
      const Eigen::VectorXd zero = Eigen::VectorXd::Zero(nv);
      const ConstVector a(zero);
      Matrix6x J(6, nv);
      for (std::size_t k = begin; k < end; ++k) {
        const ConstVector qk(Eigen::Map<const Eigen::VectorXd>(qp + k * nq, nq));
        const ConstVector vk(Eigen::Map<const Eigen::VectorXd>(vp + k * nv, nv));
        // forwardKinematics(q, v, 0), its own steps joint by joint, the second-order one
        // only where a frame's drift needs it (other joint types: the whole call)
        if (by_joint) {
          data.v[0].setZero();
          data.a[0].setZero();
          for (pinocchio::JointIndex j = 1;
               j < static_cast<pinocchio::JointIndex>(model_.njoints); ++j) {
            if (moving[j])
              step<Motion>(model_.joints[j], data.joints[j], model_, data, qk, vk, a);
            else
              step<Placement>(model_.joints[j], data.joints[j], model_, data, qk);
          }
        } else {
          pinocchio::forwardKinematics(model_, data, qk, vk, a);
        }
        pinocchio::computeJointJacobians(model_, data);
        Eigen::Map<RowMajor6x>(Jwp + k * 6 * nv, 6, nv) = data.J;
        for (std::size_t i = 0; i < nf; ++i) {
          const std::size_t ki = k * nf + i;
          const pinocchio::SE3& T = pinocchio::updateFramePlacement(model_, data, frames[i]);
          double* out = Jp + ki * 6 * nv;
          if (support.empty()) {  // mimic joints: Pinocchio's own call
            J.setZero();
            pinocchio::getFrameJacobian(model_, data, frames[i], pinocchio::LOCAL, J);
            Eigen::Map<RowMajor6x>(out, 6, nv) = J;
          } else {
            std::memset(out, 0, sizeof(double) * 6 * nv);
            const Matrix6x& J_in = data.J;
            for (const auto& col : support[i]) {
              const pinocchio::MotionRef<ConstColumn> v_in(J_in.col(col[0]));
              const pinocchio::Motion m = T.actInv(v_in);
              for (int r = 0; r < 6; ++r) out[r * nv + col[1]] = m.toVector()[r];
            }
          }
          const pinocchio::Motion acc =
              pinocchio::getFrameAcceleration(model_, data, frames[i], pinocchio::LOCAL);
          Eigen::Map<Eigen::Matrix<double, 6, 1>>(dp + ki * 6) = acc.toVector();
          Eigen::Map<RowMajor3>(Rfp + ki * 9) = T.rotation();
          Eigen::Map<Eigen::Vector3d>(pfp + ki * 3) = T.translation();
        }
        for (std::size_t i = 0; i < nl; ++i) {
          const pinocchio::SE3& T = data.oMi[joints[i]];
          Eigen::Map<RowMajor3>(Rjp + (k * nl + i) * 9) = T.rotation();
          Eigen::Map<Eigen::Vector3d>(pjp + (k * nl + i) * 3) = T.translation();
        }
      }
      // crba in a pass of its own (it recomputes the joint placements it needs): each pass
      // keeps its own part of Data in cache
      for (std::size_t k = begin; Mp != nullptr && k < end; ++k) {
        const ConstVector qk(Eigen::Map<const Eigen::VectorXd>(qp + k * nq, nq));
        pinocchio::crba(model_, data, qk, pinocchio::Convention::LOCAL);
        data.M.triangularView<Eigen::StrictlyLower>() =
            data.M.transpose().triangularView<Eigen::StrictlyLower>();
        std::memcpy(Mp + k * nv * nv, data.M.data(), sizeof(double) * nv * nv);
      }
    });
  }

  // Per sample: computeJointJacobians(q); data.J (6, nv).
  void joint_jacobians(ConstArray q, Array J_world, int threads) const {
    const std::size_t n = q.shape(0), nq = model_.nq, nv = model_.nv;
    expect("q", q, {n, nq});
    expect("J_world", J_world, {n, 6, nv});
    const double* qp = q.data();
    double* Jwp = J_world.data();
    over_samples(model_, n, threads, [&](Data& data, std::size_t begin, std::size_t end) {
      for (std::size_t k = begin; k < end; ++k) {
        const ConstVector qk(Eigen::Map<const Eigen::VectorXd>(qp + k * nq, nq));
        pinocchio::computeJointJacobians(model_, data, qk);
        Eigen::Map<RowMajor6x>(Jwp + k * 6 * nv, 6, nv) = data.J;
      }
    });
  }

  // Per sample: rnea(q, v, a), the generalized forces data.tau (nv), from and into (N, ·)
  // sample-major arrays (pin.rneaInParallel takes and gives sample columns).
  void rnea(ConstArray q, ConstArray v, ConstArray a, Array tau, int threads) const {
    const std::size_t n = q.shape(0), nq = model_.nq, nv = model_.nv;
    expect("q", q, {n, nq});
    expect("v", v, {n, nv});
    expect("a", a, {n, nv});
    expect("tau", tau, {n, nv});
    const double* qp = q.data();
    const double* vp = v.data();
    const double* ap = a.data();
    double* taup = tau.data();
    over_samples(model_, n, threads, [&](Data& data, std::size_t begin, std::size_t end) {
      for (std::size_t k = begin; k < end; ++k) {
        const ConstVector qk(Eigen::Map<const Eigen::VectorXd>(qp + k * nq, nq));
        const ConstVector vk(Eigen::Map<const Eigen::VectorXd>(vp + k * nv, nv));
        const ConstVector ak(Eigen::Map<const Eigen::VectorXd>(ap + k * nv, nv));
        pinocchio::rnea(model_, data, qk, vk, ak);
        std::memcpy(taup + k * nv, data.tau.data(), sizeof(double) * nv);
      }
    });
  }

  // Per sample: forwardKinematics(q); every joint's world placement data.oMi (4, 4).
  void placements(ConstArray q, Array T_world_joint, int threads) const {
    const std::size_t n = q.shape(0), nq = model_.nq, nj = model_.njoints;
    expect("q", q, {n, nq});
    expect("T_world_joint", T_world_joint, {n, nj, 4, 4});
    const double* qp = q.data();
    double* Tp = T_world_joint.data();
    over_samples(model_, n, threads, [&](Data& data, std::size_t begin, std::size_t end) {
      for (std::size_t k = begin; k < end; ++k) {
        const ConstVector qk(Eigen::Map<const Eigen::VectorXd>(qp + k * nq, nq));
        pinocchio::forwardKinematics(model_, data, qk);
        for (std::size_t j = 0; j < nj; ++j)
          Eigen::Map<RowMajor4>(Tp + (k * nj + j) * 16) = data.oMi[j].toHomogeneousMatrix();
      }
    });
  }

  // Per sample: forwardKinematics(q); the world rotation R (3, 3) and translation p (3) of
  // data.oMi of each joint of joint_ids, in that order (what placements gives for them).
  void joint_poses(ConstArray q, Index joint_ids, Array R_world_joint, Array p_world_joint,
                   int threads) const {
    const std::size_t n = q.shape(0), nq = model_.nq, nl = joint_ids.shape(0);
    expect("q", q, {n, nq});
    expect("R_world_joint", R_world_joint, {n, nl, 3, 3});
    expect("p_world_joint", p_world_joint, {n, nl, 3});
    const std::vector<pinocchio::JointIndex> joints = joint_indices(joint_ids);
    const double* qp = q.data();
    double* Rp = R_world_joint.data();
    double* pp = p_world_joint.data();
    over_samples(model_, n, threads, [&](Data& data, std::size_t begin, std::size_t end) {
      for (std::size_t k = begin; k < end; ++k) {
        const ConstVector qk(Eigen::Map<const Eigen::VectorXd>(qp + k * nq, nq));
        pinocchio::forwardKinematics(model_, data, qk);
        for (std::size_t i = 0; i < nl; ++i) {
          const pinocchio::SE3& T = data.oMi[joints[i]];
          Eigen::Map<RowMajor3>(Rp + (k * nl + i) * 9) = T.rotation();
          Eigen::Map<Eigen::Vector3d>(pp + (k * nl + i) * 3) = T.translation();
        }
      }
    });
  }

 private:
  std::vector<pinocchio::FrameIndex> frame_indices(const Index& frame_ids) const {
    std::vector<pinocchio::FrameIndex> frames(frame_ids.shape(0));
    for (std::size_t i = 0; i < frames.size(); ++i) {
      const std::int64_t f = frame_ids(i);
      if (f < 0 || f >= model_.nframes)
        throw std::invalid_argument("frame id " + std::to_string(f) + " is not in the model (" +
                                    std::to_string(model_.nframes) + " frames)");
      frames[i] = static_cast<pinocchio::FrameIndex>(f);
    }
    return frames;
  }

  std::vector<pinocchio::JointIndex> joint_indices(const Index& joint_ids) const {
    std::vector<pinocchio::JointIndex> joints(joint_ids.shape(0));
    for (std::size_t i = 0; i < joints.size(); ++i) {
      const std::int64_t j = joint_ids(i);
      if (j < 0 || j >= model_.njoints)
        throw std::invalid_argument("joint id " + std::to_string(j) + " is not in the model (" +
                                    std::to_string(model_.njoints) + " joints)");
      joints[i] = static_cast<pinocchio::JointIndex>(j);
    }
    return joints;
  }

  // Per frame, the (data.J column, output column) pairs getFrameJacobian (LOCAL) writes, in
  // its order: translateJointJacobian's pass over the non-mimic parents of the frame's
  // joint's last column. Empty (no frame) when the model has mimic joints.
  std::vector<std::vector<std::array<int, 2>>> frame_support(
      const std::vector<pinocchio::FrameIndex>& frames) const {
    std::vector<std::vector<std::array<int, 2>>> support;
    if (!model_.mimicking_joints.empty() || model_.nvExtended != model_.nv) return support;
    const Data data(model_);
    for (const pinocchio::FrameIndex f : frames) {
      const pinocchio::JointIndex joint = model_.frames[f].parentJoint;
      std::vector<std::array<int, 2>> columns;
      for (int j = model_.idx_vExtendeds[joint] + model_.nvExtendeds[joint] - 1; j >= 0;
           j = data.non_mimic_parents_fromRow[static_cast<std::size_t>(j)])
        columns.push_back({j, data.idx_vExtended_to_idx_v_fromRow[static_cast<std::size_t>(j)]});
      support.push_back(std::move(columns));
    }
    return support;
  }

  Model model_;
};

}  // namespace

NB_MODULE(_kernels, m) {
  m.doc() = "Batched Pinocchio kernels over samples (virtualskin.pipeline.kernels is their face).";
  // the interface revision kernels.py expects (a stale build of an editable install differs)
  m.attr("ABI") = 4;
  nb::class_<KernelModel>(m, "KernelModel")
      .def(nb::init<nb::bytes>(), nb::arg("serialized"),
           "A C++ copy of a Pinocchio model from its binary serialization (saveToBinary).")
      .def_prop_ro("nq", &KernelModel::nq)
      .def_prop_ro("nv", &KernelModel::nv)
      .def_prop_ro("njoints", &KernelModel::njoints)
      .def_prop_ro("nframes", &KernelModel::nframes)
      .def("frame_terms", &KernelModel::frame_terms, nb::arg("q"), nb::arg("v"),
           nb::arg("frame_ids"), nb::arg("joint_ids"), nb::arg("jacobian"), nb::arg("drift"),
           nb::arg("R_world_frame"), nb::arg("p_world_frame"), nb::arg("J_world"),
           nb::arg("R_world_joint"), nb::arg("p_world_joint"), nb::arg("mass").none(),
           nb::arg("threads"))
      .def("joint_jacobians", &KernelModel::joint_jacobians, nb::arg("q"), nb::arg("J_world"),
           nb::arg("threads"))
      .def("rnea", &KernelModel::rnea, nb::arg("q"), nb::arg("v"), nb::arg("a"), nb::arg("tau"),
           nb::arg("threads"))
      .def("placements", &KernelModel::placements, nb::arg("q"), nb::arg("T_world_joint"),
           nb::arg("threads"))
      .def("joint_poses", &KernelModel::joint_poses, nb::arg("q"), nb::arg("joint_ids"),
           nb::arg("R_world_joint"), nb::arg("p_world_joint"), nb::arg("threads"));
}
